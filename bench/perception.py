"""Perception benchmark: the embedded default on the real frames (object counts, a picture of
the masks) and its speed at 640x480 and 1280x720, against a plain back-projection of the same
frame as the in-run baseline.

    python bench/perception.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import REPORT, SHARED_DATA, contact_sheet, machine, table, write_section
from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.clouds import backproject
from warpgrasp.pipelines.perception import Perception
from warpgrasp.synthetic import D435_640, D435_1280, tabletop_scene

EXPECTED = {"tabletop_00": 10, "tabletop_04": 4, "tabletop_07": 5}


def timed(fn, repeats: int = 5) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def overlay(frame: RGBDFrame, masks: list[np.ndarray]) -> Image.Image:
    img = frame.color.astype(float).copy()
    rng = np.random.default_rng(0)
    boxes = []
    for m in masks:
        c = rng.uniform(40, 255, 3)
        img[m] = 0.45 * img[m] + 0.55 * c
        ys, xs = np.nonzero(m)
        boxes.append((xs.min(), ys.min(), xs.max(), ys.max()))
    out = Image.fromarray(img.astype(np.uint8))
    draw = ImageDraw.Draw(out)
    for i, b in enumerate(boxes):
        draw.rectangle(b, outline=(255, 255, 255), width=2)
        draw.text((b[0] + 3, b[1] + 2), str(i), fill=(255, 255, 255))
    return out


def main() -> None:
    torch.set_num_threads(2)
    perception = Perception()
    rows, pics = [], []
    for name, expected in EXPECTED.items():
        folder = SHARED_DATA / "frames" / name
        if not folder.exists():
            continue
        frame = RGBDFrame.load(folder)
        res = perception(frame)
        secs = timed(lambda f=frame: perception(f))
        base = timed(lambda f=frame: backproject(f.depth_m, f.camera))
        rows.append(
            [
                name,
                f"{frame.camera.width}x{frame.camera.height}",
                expected,
                len(res.objects),
                f"{secs:.3f}",
                f"{base * 1000:.1f}",
            ]
        )
        pics.append(overlay(frame, [o.mask for o in res.objects]).resize((480, 360)))
    for label, cam in (("synthetic 640x480", D435_640), ("synthetic 1280x720", D435_1280)):
        scene = tabletop_scene(
            ["mug", "box", "bottle", "bowl", "cup"], seed=0, camera=cam, distance=0.85
        )
        res = perception(scene.frame)
        secs = timed(lambda f=scene.frame: perception(f))
        base = timed(lambda f=scene.frame: backproject(f.depth_m, f.camera))
        rows.append(
            [
                label,
                f"{cam.width}x{cam.height}",
                5,
                len(res.objects),
                f"{secs:.3f}",
                f"{base * 1000:.1f}",
            ]
        )
    text = table(
        [
            "frame",
            "size",
            "objects on the table",
            "objects found",
            "seconds (median of 5)",
            "baseline: back-projection alone, ms",
        ],
        rows,
    )
    print(text)
    contact_sheet(pics, REPORT.parent / "perception_masks.png")
    write_section(
        "perception",
        f"""## Perception: the embedded default (`bench/perception.py`)

Machine: {machine()}.
The clutter segmenter (`warpgrasp/pipelines/segmentation`: the support plane by RANSAC, depth
steps and concave creases, proposals cut along them, parts merged, stacked objects split,
verification against the table, occluded pieces joined, flat objects by colour), then each
object's cloud cleaned (flying pixels, DBSCAN, statistical outliers). Targets (issue #17): 0.6 s
at 640x480, 1.2 s at 1280x720; every object on the table found, none split or merged.

{text}

![masks found on the real frames](perception_masks.png)
""",
    )


if __name__ == "__main__":
    main()
