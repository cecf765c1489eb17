"""CPD benchmark: our low-rank torch CPD against pycpd on the clouds warp learning registers
(a mug's canonical subsample onto another mug's 2,000-point cloud).

    python bench/cpd.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import chamfer_mm, machine, table, write_section
from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.cpd import CPDSource, register_nonrigid
from warpgrasp.models.shape.learning import sample_surface


def main() -> None:
    torch.set_num_threads(2)
    from pycpd import DeformableRegistration

    src = sample_surface(procedural.generate("mug", 0), 1500, seed=0)
    tgt = sample_surface(procedural.generate("mug", 3), 2000, seed=1)
    beta, alpha, iters = 0.06, 0.01, 100
    rows = []
    results = {}
    for name, kwargs in [
        ("pycpd (full kernel)", {}),
        ("pycpd (low_rank=True)", {"low_rank": True}),
    ]:
        t0 = time.perf_counter()
        reg = DeformableRegistration(
            X=tgt, Y=src, alpha=alpha, beta=beta, max_iterations=iters, tolerance=0.0, **kwargs
        )
        warped, _ = reg.register()
        results[name] = (warped, time.perf_counter() - t0, reg.iteration)
    for name, rank in [("warpgrasp (full kernel)", None), ("warpgrasp (rank 150)", 150)]:
        t0 = time.perf_counter()
        source = CPDSource.prepare(src, beta, rank)
        res = register_nonrigid(
            source, tgt, alpha=alpha, beta=beta, max_iterations=iters, tolerance=0.0
        )
        results[name] = (res.warped, time.perf_counter() - t0, res.iterations)
    t0 = time.perf_counter()
    source = CPDSource.prepare(src, beta, 150)
    prep = time.perf_counter() - t0
    ref = results["pycpd (full kernel)"][0]
    for name, (warped, secs, it) in results.items():
        rows.append(
            [
                name,
                f"{secs:.2f}",
                it,
                f"{chamfer_mm(warped, tgt):.2f}",
                f"{np.median(np.linalg.norm(warped - ref, axis=1)) * 1000:.3f}",
            ]
        )
        print(rows[-1], flush=True)
    text = table(
        [
            "implementation",
            "seconds",
            "iterations",
            "Chamfer to target mm",
            "median distance to pycpd full, mm",
        ],
        rows,
    )
    write_section(
        "cpd",
        f"""## CPD implementations (`bench/cpd.py`)

Machine: {machine()}.
A 1,500-point canonical mug cloud warped onto a 2,000-point cloud of another mug, alpha {alpha},
beta {beta} m, exactly {iters} iterations each (tolerance 0). In warp learning the source kernel and its
eigen-decomposition ({prep:.2f} s here) are computed once and reused for every instance.

{text}
""",
    )


if __name__ == "__main__":
    main()
