"""Warp-learning benchmark: time and peak memory to learn a mug model from the 20 real meshes in
../shared/data/meshes/mugs_train, with each canonical selection.

    python bench/learn.py [--selections approx,exhaustive]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import SHARED_DATA, machine, table, write_section

CHILD = """
import json, resource, sys, time, torch
torch.set_num_threads(2)
from warpgrasp.models.shape.learning import LearnConfig, learn_shape_model, load_meshes
meshes, paths = load_meshes(sys.argv[1])
t0 = time.perf_counter()
model = learn_shape_model(meshes, "mug", LearnConfig(canonical=sys.argv[2]), paths)
seconds = time.perf_counter() - t0
model.save(sys.argv[3])
print(json.dumps({"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "canonical": model.metadata["canonical_index"], "points": model.num_points}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--selections", default="approx,exhaustive")
    ap.add_argument("--out-dir", default="/tmp")
    args = ap.parse_args()
    mesh_dir = SHARED_DATA / "meshes" / "mugs_train"
    if not mesh_dir.is_dir():
        sys.exit(f"needs {mesh_dir}")
    rows = []
    for sel in args.selections.split(","):
        out = Path(args.out_dir) / f"mugs_{sel}.npz"
        t0 = time.perf_counter()
        res = subprocess.run(
            [sys.executable, "-c", CHILD, str(mesh_dir), sel, str(out)],
            capture_output=True,
            text=True,
            check=True,
        )
        info = json.loads(res.stdout.strip().splitlines()[-1])
        print(sel, info, f"(wall {time.perf_counter() - t0:.0f} s)", flush=True)
        rows.append(
            [
                sel,
                20,
                f"{info['seconds']:.0f}",
                f"{info['peak_rss_mb'] / 1024:.2f}",
                info["canonical"],
            ]
        )
    text = table(
        ["canonical selection", "meshes", "seconds", "peak RSS GiB", "canonical index"], rows
    )
    print(text)
    write_section(
        "learn",
        f"""## Warp learning (`bench/learn.py`)

Machine: {machine()}.
The 20 real mug meshes of `../shared/data/meshes/mugs_train`, 8 components, alpha 0.01, our
low-rank torch CPD (2,000-point clouds, CPD on a 1,500-point canonical subsample, the field then
evaluated at all ~10,700 canonical points). Each run in a fresh process; peak RSS of that process.
Target: approximate selection under 10 minutes, under 8 GiB.

{text}
""",
    )


if __name__ == "__main__":
    main()
