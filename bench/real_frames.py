"""The annotated real frames (REAL: ../shared/data/annotations.json, one pixel inside every
object): objects alone in their mask, merged, missed, spurious masks and the perception time,
per frame and in all, for the clutter segmenter (the default) and the tabletop segmenter
(WARPGRASP_GEOMETRIC_SEGMENTER=tabletop, the earlier default: the baseline) in the same run; and a picture of the masks on the cluttered frames.
Then the whole pipeline as POST /predict runs it: bundled-category objects named right, offered a
grasp, reported too wide for the stroke, and the score's calibration; beside it the same pipeline
without the naming's shape cues (NamingConfig.shape_cues=False), in the same run.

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
from warpgrasp.pipelines.factory import build_pipeline, bundled_models
from warpgrasp.pipelines.perception import Perception
from warpgrasp.pipelines.segmentation.metrics import score_points
from warpgrasp.results import PredictOptions
from warpgrasp.settings import Settings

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
    naming = naming_table(ann)
    print(naming)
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

### Names, grasps and scores through the whole pipeline

The objects of the bundled categories (annotations without `out`), as `POST /predict` answers
for each frame (default settings; seed 0). Named right: the label is one the annotation accepts;
a merged or missed object counts as wrong. Grasped: at least one feasible grasp. Too wide: no
grasp, and `no_grasp_reason` says the object is wider than the 85 mm stroke at every angle.
Score >= 0.5: of the objects scored at least 0.5, how many are named right (the issue's
calibration target is 90%). Out of category: the annotations with `out` (a drill, markers,
lego bricks, toys), named as accepted: "unknown" or a name the annotation accepts (a lego
brick may be a box), alone in its mask (the issue asks for all of them). "without shape
cues": the same pipeline with
`NamingConfig.shape_cues=False` (no open-top or footprint cue; the size priors stay), same run.

{naming}
""",
    )


def naming_table(ann: dict) -> str:
    rows = []
    for variant in ("default", "without shape cues"):
        pipeline = build_pipeline(Settings(), bundled_models())
        if variant != "default":
            from dataclasses import replace

            pipeline.shapes.naming = replace(pipeline.shapes.naming, shape_cues=False)
        # objects, named, grasped, too wide, scored>=.5, right; out of category, named as accepted
        total = np.zeros(8, dtype=int)
        for name, objs in ann.items():
            frame = RGBDFrame.load(SHARED_DATA / "frames" / name)
            res = pipeline.predict(frame, PredictOptions(include_mask=True, mesh_format="none"))
            masks = [o.mask.decode() for o in res.objects if o.mask is not None]
            s = score_points(masks, [tuple(o["xy"]) for o in objs])
            counts = np.zeros(8, dtype=int)
            for j, g in enumerate(objs):
                if g.get("out"):  # "unknown" or a name the annotation accepts; merged: wrong
                    counts[6] += 1
                    counts[7] += j in s.alone_ids and res.objects[s.owner[j]].label in g["ok"]
                    continue
                counts[0] += 1
                if j not in s.alone_ids:
                    continue  # merged or missed: wrong, and no grasp of its own
                o = res.objects[s.owner[j]]
                right = o.label in g["ok"]
                counts[1] += right
                counts[2] += bool(o.grasps)
                counts[3] += bool(o.no_grasp_reason and o.no_grasp_reason.startswith("too wide"))
                if o.score >= 0.5:
                    counts[4] += 1
                    counts[5] += right
            total += counts
            rows.append(
                [variant, name, *counts[:4], f"{counts[5]}/{counts[4]}", f"{counts[7]}/{counts[6]}"]
            )
        pct = 100 * total[1] / max(1, total[0])
        rows.append(
            [
                f"**{variant}, all**",
                "",
                total[0],
                f"{total[1]} ({pct:.0f}%)",
                f"{total[2]} ({100 * total[2] / max(1, total[0]):.0f}%)",
                total[3],
                f"{total[5]}/{total[4]}",
                f"{total[7]}/{total[6]}",
            ]
        )
    return table(
        [
            "naming",
            "frame",
            "objects",
            "named right",
            "grasped",
            "too wide",
            "right at score >= 0.5",
            "out of category, named as accepted",
        ],
        rows,
    )


if __name__ == "__main__":
    main()
