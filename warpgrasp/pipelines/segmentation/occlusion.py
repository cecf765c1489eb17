"""Joining the pieces of one object that another hides the middle of: a box lying behind a
standing box shows as two pieces, one either side of it. Two pieces are one object when the
object between them is in front of both at their borders with it and reaches down past their
tops (it stands before them, not on one of them: a cup on a box beside another box of that
height, in our synthetic clutter), the line between them runs across that object, and their
tops stand at one height over the table (two objects either side
of a third rarely do to within a centimetre; on OSD's learn scenes the one pair of different
objects at one height was behind nothing, and the pieces of one object stood within 4 mm)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..image_boxes import box_of
from .masks import dilate
from .merging import chromaticity


@dataclass(frozen=True)
class OcclusionConfig:
    band_px: int = 3  # borders are compared this far either side (640x480)
    min_step_m: float = 0.02  # the object between is at least this much nearer at each border
    max_top_difference_m: float = 0.01  # the pieces' tops (90th percentile heights) agree
    min_cover: float = 0.8  # of the line between the pieces, outside them, on the one between
    max_colour_distance: float = 0.12  # one object's two sides (printed faces differ: 0.06-0.1)
    max_extent_m: float = 0.5  # the joined object is at most this long on the table


def _border_depths(
    z: np.ndarray, near: np.ndarray, mask: np.ndarray, grown_other: np.ndarray
) -> float:
    """The median depth of ``mask``'s pixels within ``grown_other`` (NaN where none has
    depth: the shadow a nearer object casts for the camera's projector often lies just there)."""
    zs = z[mask & grown_other & near]
    return float(np.nanmedian(zs)) if np.isfinite(zs).any() else float("nan")


def _in_front(
    z: np.ndarray, piece: np.ndarray, between: np.ndarray, band: int, config: OcclusionConfig
) -> bool:
    """Is ``between`` nearer the camera than ``piece`` where they meet? The border band widens
    once when the narrow one has no depth on a side."""
    for width in (band, 3 * band):
        grown_piece = dilate(piece, width)
        grown_between = dilate(between, width)
        near = np.isfinite(z)
        zp = _border_depths(z, near, piece, grown_between)
        zb = _border_depths(z, near, between, grown_piece)
        if np.isfinite(zp) and np.isfinite(zb):
            return zp - zb >= config.min_step_m
    return False


def _line_cover(a: np.ndarray, b: np.ndarray, between: np.ndarray) -> float:
    """The share of the image line between the centroids of ``a`` and ``b``, outside both, that
    lies on ``between``."""
    ca = np.argwhere(a).mean(0)
    cb = np.argwhere(b).mean(0)
    steps = int(np.ceil(np.abs(cb - ca).max())) + 1
    line = np.round(ca + np.linspace(0.0, 1.0, steps)[:, None] * (cb - ca)).astype(int)
    ys, xs = line[:, 0], line[:, 1]
    outside = ~a[ys, xs] & ~b[ys, xs]
    if not outside.any():
        return 0.0
    return float(between[ys, xs][outside].mean())


def join_occluded(
    masks: list[np.ndarray],
    points: np.ndarray,
    height: np.ndarray,
    planar: np.ndarray,
    color: np.ndarray,
    config: OcclusionConfig = OcclusionConfig(),
) -> list[np.ndarray]:
    """``masks`` with the pieces of each hidden-in-the-middle object joined (largest first
    kept in place of the pieces). ``points`` (H, W, 3) camera frame, NaN unknown; ``height``
    (H, W) above the table; ``planar`` (H, W, 2) position along the table."""
    n = len(masks)
    if n < 3:
        return masks
    band = max(1, round(config.band_px * masks[0].shape[1] / 640))
    # everything below happens in the box around the objects (it took 70 ms a frame on the
    # whole of tabletop_00's, 32-41 ms in the box)
    box = box_of(np.logical_or.reduce(masks), 3 * band + 1)
    full = masks
    masks = [m[box] for m in masks]
    points, height, planar, color = points[box], height[box], planar[box], color[box]
    z = points[..., 2]
    grown = [dilate(m, band) for m in masks]
    with np.errstate(invalid="ignore"):
        known = [np.isfinite(height[m]).any() for m in masks]
        tops = [
            float(np.nanpercentile(height[m], 90)) if k else np.nan
            for m, k in zip(masks, known, strict=True)
        ]
        bases = [
            float(np.nanpercentile(height[m], 5)) if k else np.nan
            for m, k in zip(masks, known, strict=True)
        ]
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for c in range(n):
        beside = [p for p in range(n) if p != c and (grown[c] & masks[p]).any()]
        for i, a in enumerate(beside):
            for b in beside[i + 1 :]:
                if root(a) == root(b) or (grown[a] & masks[b]).any():
                    continue  # already one, or touching: the merging stage's question
                if not abs(tops[a] - tops[b]) <= config.max_top_difference_m:
                    continue
                if not bases[c] <= min(tops[a], tops[b]) - config.min_step_m:
                    continue  # it stands on one of them
                colour = np.linalg.norm(
                    chromaticity(color, masks[a]) - chromaticity(color, masks[b])
                )
                if colour > config.max_colour_distance:
                    continue
                xy = planar[masks[a] | masks[b]]
                xy = xy[np.isfinite(xy).all(1)]
                if len(xy) == 0 or np.ptp(xy, axis=0).max() > config.max_extent_m:
                    continue
                if _line_cover(masks[a], masks[b], masks[c]) < config.min_cover:
                    continue
                if _in_front(z, masks[a], masks[c], band, config) and _in_front(
                    z, masks[b], masks[c], band, config
                ):
                    parent[root(b)] = root(a)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    if len(groups) == n:
        return full
    joined = [np.logical_or.reduce([full[i] for i in g]) for g in groups.values()]
    return sorted(joined, key=lambda m: -int(m.sum()))
