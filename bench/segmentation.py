"""Segmentation benchmark: the clutter segmenter (the default) against the tabletop segmenter
(WARPGRASP_GEOMETRIC_SEGMENTER=tabletop, the earlier default) as the baseline, in the same run, with the protocol of unseen-object
instance segmentation papers (overlap and boundary P/R/F after Hungarian matching, %75).

- REAL: the 45 OSD "learn" scenes in ../shared/data/osd_learn (Kinect, per-object truth).
- SYNTHETIC (ours, and flattering): rendered clutter, objects touching (0-1 cm apart), lying
  on their side, standing on boxes and hiding each other, at 640x480 and 1280x720.

    python bench/segmentation.py [--synthetic N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import SHARED_DATA, machine, table, write_section
from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.segmentation import segment_clutter
from warpgrasp.pipelines.segmentation.metrics import (
    SegmentationScore,
    label_image,
    score_segmentation,
)
from warpgrasp.pipelines.tabletop import segment_tabletop
from warpgrasp.synthetic import D435_640, D435_1280, clutter_scene

SEGMENTERS = {
    "clutter": segment_clutter,
    "tabletop (the earlier default; baseline)": segment_tabletop,
}
CATEGORIES = ["mug", "box", "bottle", "bowl", "cup", "can", "box", "plate"]


def run(frames, truths) -> dict[str, tuple[list[SegmentationScore], list[float]]]:
    out = {}
    for name, fn in SEGMENTERS.items():
        scores, secs = [], []
        for frame, truth in zip(frames, truths, strict=True):
            t0 = time.perf_counter()
            masks = fn(frame).masks
            secs.append(time.perf_counter() - t0)
            scores.append(score_segmentation(label_image(masks, truth.shape), truth))
        out[name] = (scores, secs)
    return out


def rows(label: str, results) -> list[list[str]]:
    out = []
    for name, (scores, secs) in results.items():
        m = {k: np.mean([getattr(s, k) for s in scores]) for k in SegmentationScore.__annotations__}
        out.append(
            [
                label,
                name,
                str(len(scores)),
                f"{m['precision']:.3f}",
                f"{m['recall']:.3f}",
                f"**{m['f_measure']:.3f}**",
                f"{m['boundary_precision']:.3f}",
                f"{m['boundary_recall']:.3f}",
                f"{m['boundary_f_measure']:.3f}",
                f"{m['objects_over_75']:.3f}",
                f"{np.median(secs):.2f}",
            ]
        )
    return out


def synthetic(n: int, camera) -> tuple[list[RGBDFrame], list[np.ndarray]]:
    frames, truths = [], []
    for seed in range(n):
        rng = np.random.default_rng(1000 + seed)
        cats = list(rng.choice(CATEGORIES, int(rng.integers(4, 8))))
        scene = clutter_scene(cats, seed=1000 + seed, camera=camera)
        frames.append(scene.frame)
        truths.append(scene.masks + 1)
    return frames, truths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--synthetic", type=int, default=12, help="rendered scenes per image size")
    args = ap.parse_args()
    body = []
    osd = sorted(
        (SHARED_DATA / "osd_learn").glob("*/labels.png"),
        key=lambda p: int("".join(c for c in p.parent.name if c.isdigit())),
    )
    if osd:
        frames = [RGBDFrame.load(p.parent) for p in osd]
        truths = [np.array(Image.open(p)).astype(np.int64) for p in osd]
        body += rows("REAL: OSD learn", run(frames, truths))
    for camera in (D435_640, D435_1280):
        frames, truths = synthetic(args.synthetic, camera)
        body += rows(f"SYNTHETIC clutter {camera.width}x{camera.height}", run(frames, truths))
    text = table(
        [
            "data",
            "segmenter",
            "frames",
            "overlap P",
            "overlap R",
            "overlap F",
            "boundary P",
            "boundary R",
            "boundary F",
            "%75",
            "median s",
        ],
        body,
    )
    print(text)
    write_section(
        "segmentation",
        f"""## Segmentation in clutter (`bench/segmentation.py`)

Machine: {machine()}.
Overlap P/R/F: predicted masks matched to true objects by the Hungarian algorithm on pixel
F-measure; precision = matched true-positive pixels / predicted object pixels, recall = the same
/ true object pixels; boundary P/R/F on mask outlines with a 3-pixel tolerance; %75 = true
objects matched with F > 0.75; each averaged over frames. REAL rows are the OSD learn scenes
(real Kinect frames, the judge); SYNTHETIC rows are our own rendered clutter (objects 0-1 cm
apart, lying, stacked, overlapping in view; seeds 1000+), where we develop. The baseline is the
tabletop segmenter (the earlier default), in the same run. Times are the segmenter alone. Boundary F
is lower than the baseline's on OSD: the clutter masks stop a few pixels short of an object's
silhouette where the depth step marks it.

{text}
""",
    )


if __name__ == "__main__":
    main()
