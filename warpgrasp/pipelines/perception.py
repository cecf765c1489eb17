"""The perception stage: an RGB-D frame -> per-object clouds (camera frame) and the support
plane. With a detector, its boxes (and SAM's masks, when configured) pick the objects; without
one, the embedded geometric default does: the clutter segmenter (``segmentation``), or the
earlier tabletop one (``tabletop``, kept as the benchmarks' baseline) when asked for."""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..frames import RGBDFrame
from ..models.detectors.base import Detector
from .clouds import CloudConfig, ObjectCloud, backproject, mask_to_cloud, usable_depth
from .segmentation import ClutterConfig, segment_clutter
from .tabletop import SupportPlane, TabletopConfig, find_support_plane, segment_tabletop


@dataclass
class PerceptionResult:
    objects: list[ObjectCloud]
    plane: SupportPlane | None
    timings_ms: dict[str, float] = field(default_factory=dict)


class Perception:
    """Frame -> objects. ``detector`` and ``segmenter`` are optional backends. Without a
    detector, ``default_segmenter`` picks the geometric one: ``"clutter"`` (objects that
    touch, stack and hide each other) or ``"tabletop"`` (the earlier DBSCAN split).
    ``cloud_threads``: how many objects' clouds are cleaned at once."""

    def __init__(
        self,
        detector: Detector | None = None,
        segmenter: object | None = None,
        cloud_config: CloudConfig = CloudConfig(),
        tabletop_config: TabletopConfig = TabletopConfig(),
        default_segmenter: str = "clutter",
        clutter_config: ClutterConfig = ClutterConfig(),
        cloud_threads: int = 2,
    ):
        if default_segmenter not in ("clutter", "tabletop"):
            raise ValueError(f"default_segmenter: {default_segmenter!r} is not clutter or tabletop")
        self.detector = detector
        self.segmenter = segmenter
        self.cloud_config = cloud_config
        self.tabletop_config = tabletop_config
        self.default_segmenter = default_segmenter
        self.clutter_config = clutter_config
        self.cloud_threads = cloud_threads

    def __call__(
        self, frame: RGBDFrame, classes: Sequence[str] | None = None, max_objects: int | None = None
    ) -> PerceptionResult:
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        if self.detector is None:
            seg = (
                segment_clutter(frame, self.clutter_config)
                if self.default_segmenter == "clutter"
                else segment_tabletop(frame, self.tabletop_config)
            )
            timings["segment_ms"] = (time.perf_counter() - t0) * 1000
            plane = seg.plane
            usable = usable_depth(frame, self.cloud_config)
            objects = self._clouds(frame, list(seg.masks), usable, plane=plane)
        else:
            plane = self._plane(frame)
            timings["plane_ms"] = (time.perf_counter() - t0) * 1000
            t1 = time.perf_counter()
            dets = self.detector.detect(frame.color, list(classes or []))
            timings["detect_ms"] = (time.perf_counter() - t1) * 1000
            t1 = time.perf_counter()
            if self.segmenter is not None and len(dets):
                masks, _ = self.segmenter.segment(frame.color, dets.boxes)  # type: ignore[attr-defined]
            else:
                masks = (
                    np.stack([_box_mask(b, frame.depth.shape) for b in dets.boxes])
                    if len(dets)
                    else []
                )
            timings["segment_ms"] = (time.perf_counter() - t1) * 1000
            off_table = self._off_table(frame, plane)
            usable = usable_depth(frame, self.cloud_config)
            objects = self._clouds(
                frame,
                [m & off_table for m in masks],
                usable,
                [str(x) for x in dets.labels],
                [float(x) for x in dets.scores],
                plane=plane,
            )
        timings["clouds_ms"] = (time.perf_counter() - t0) * 1000 - sum(timings.values())
        objects.sort(key=lambda o: -o.score * o.num_points)
        if max_objects is not None:
            objects = objects[:max_objects]
        return PerceptionResult(objects, plane, timings)

    def _clouds(
        self,
        frame: RGBDFrame,
        masks: list[np.ndarray],
        usable: np.ndarray,
        labels: list[str] | None = None,
        scores: list[float] | None = None,
        plane: SupportPlane | None = None,
    ) -> list[ObjectCloud]:
        """Each mask's clean cloud (those with too few points left out), on ``cloud_threads``
        threads: the KD-trees, DBSCAN and the distance transforms release the GIL. Each mask
        draws from its own generator, so the clouds do not depend on the threads' order."""
        labels = ["unknown"] * len(masks) if labels is None else labels
        scores = [1.0] * len(masks) if scores is None else scores
        if not len(masks) == len(labels) == len(scores):
            raise ValueError(f"{len(masks)} masks for {len(labels)} labels, {len(scores)} scores")

        def one(k: int) -> ObjectCloud | None:
            rng = np.random.default_rng([0, k])
            return mask_to_cloud(
                frame, masks[k], self.cloud_config, rng, labels[k], scores[k], usable, plane
            )

        if self.cloud_threads <= 1 or len(masks) <= 1:
            clouds = [one(k) for k in range(len(masks))]
        else:
            with ThreadPoolExecutor(self.cloud_threads, thread_name_prefix="clouds") as pool:
                clouds = list(pool.map(one, range(len(masks))))
        return [c for c in clouds if c is not None]

    def _plane(self, frame: RGBDFrame) -> SupportPlane | None:
        depth = frame.depth_m
        pts, _ = backproject(
            np.where(depth <= self.tabletop_config.max_depth_m, depth, 0.0), frame.camera
        )
        return find_support_plane(pts, self.tabletop_config) if len(pts) else None

    def _off_table(self, frame: RGBDFrame, plane: SupportPlane | None) -> np.ndarray:
        """Pixels that are not the support plane (so a box mask keeps the object, not the table)."""
        h, w = frame.depth.shape
        if plane is None:
            return np.ones((h, w), dtype=bool)
        pts, pix = backproject(frame.depth_m, frame.camera)
        keep = np.ones(h * w, dtype=bool)
        keep[pix[plane.height(pts) <= self.tabletop_config.min_height_m]] = False
        return keep.reshape(h, w)


def _box_mask(box: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, dtype=bool)
    x0, y0, x1, y1 = (round(float(v)) for v in box)
    m[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = True
    return m
