"""Run every benchmark in turn (``make bench``); each writes its section of docs/BENCHMARKS.md."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = [
    "cpd.py",
    "learn.py",
    "shape_fit.py",
    "perception.py",
    "segmentation.py",
    "real_frames.py",
    "grasp_transfer.py",
    "grasp_success.py",
    "grasp_success.py --meshes household",
    "placement.py --trials 30",  # 15 min with the rendered frames and the real mugs; 100: --trials 100
    "service.py",
    "ray_scaling.py",
    "mutation.py",  # last: it reruns the fast tier's tests of each mutant (about 6 min)
]


def main() -> int:
    failed = []
    for name in ORDER:
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)
        script, *args = name.split()
        rc = subprocess.call([sys.executable, str(HERE / script), *args])
        print(f"== {name}: exit {rc} in {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
