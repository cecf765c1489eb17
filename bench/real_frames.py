"""The annotated real frames (REAL: ../shared/data/annotations.json, one pixel inside every
object): objects alone in their mask, merged, missed, spurious masks and the perception time,
per frame and in all, for the clutter segmenter (the default) and the tabletop segmenter
(WARPGRASP_GEOMETRIC_SEGMENTER=tabletop, the earlier default: the baseline) in the same run; and a picture of the masks on the cluttered frames.

    python bench/real_frames.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.perception import overlay
from bench.report import REPORT, SHARED_DATA, contact_sheet, machine, table, write_section
from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.perception import Perception
from warpgrasp.pipelines.segmentation.metrics import score_points

PICTURED = ("tabletop_02", "tabletop_06")


def main() -> None:
    torch.set_num_threads(2)
    path = SHARED_DATA / "annotations.json"
    if not path.exists():
        print(f"no annotations at {path}: nothing to measure")
        return
    ann = {k: v for k, v in json.loads(path.read_text()).items() if not k.startswith("_")}
    rows, pics = [], []
    for seg in ("clutter", "tabletop"):
        perception = Perception(default_segmenter=seg)
        total = np.zeros(5, dtype=int)
        times = []
        for name, objs in ann.items():
            frame = RGBDFrame.load(SHARED_DATA / "frames" / name)
            perception(frame)  # warm
            t0 = time.perf_counter()
            res = perception(frame)
            secs = time.perf_counter() - t0
            times.append(secs)
            s = score_points([o.mask for o in res.objects], [tuple(o["xy"]) for o in objs])
            counts = [s.objects, s.alone, s.merged, s.missed, s.spurious]
            total += counts
            rows.append(
                [seg, name, f"{frame.camera.width}x{frame.camera.height}", *counts, f"{secs:.2f}"]
            )
            if seg == "clutter" and name in PICTURED:
                pics.append(overlay(frame, [o.mask for o in res.objects]).resize((480, 360)))
        rows.append([f"**{seg}, all**", "", "", *total, f"median {np.median(times):.2f}"])
    text = table(
        [
            "segmenter",
            "frame",
            "size",
            "objects",
            "alone",
            "merged",
            "missed",
            "spurious masks",
            "perception s",
        ],
        rows,
    )
    print(text)
    contact_sheet(pics, REPORT.parent / "real_clutter_masks.png")
    write_section(
        "real_frames",
        f"""## Real annotated frames (`bench/real_frames.py`)

Machine: {machine()}.
REAL frames only (tabletop_00, _02, _04, _06, _07 at 640x480 and bin_sequence/000 at 1280x720),
one annotated pixel per object. Alone: the smallest mask holding the object's pixel (dilated
4 px) holds no other annotated pixel; merged: it does; missed: no mask holds it; spurious: masks
that hold no annotated pixel (a split-off part, a table patch). Masks are the objects
`POST /predict` returns (after each object's cloud is cleaned). Perception time: the whole
perception stage, second call. The baseline is the tabletop segmenter (the earlier default), same run.

{text}

![clutter segmenter on tabletop_02 and tabletop_06](real_clutter_masks.png)
""",
    )


if __name__ == "__main__":
    main()
