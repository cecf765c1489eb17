"""Where one object ends and another begins, from the surface alone: depth steps (an object in
front of another) and concave creases (where two convex parts meet: a can standing on a tin, a
box leaning on a box). Convex folds (a box's own edges) and gentle concavity (a bowl's inside,
which bends a few degrees per centimetre) are not boundaries."""

from __future__ import annotations

import numpy as np


def _shift(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """a[y + dy, x + dx] at (y, x), NaN past the border."""
    out = np.full_like(a, np.nan)
    h, w = a.shape[:2]
    ys = slice(max(0, -dy), min(h, h - dy))
    xs = slice(max(0, -dx), min(w, w - dx))
    yd = slice(max(0, dy), min(h, h + dy))
    xd = slice(max(0, dx), min(w, w + dx))
    out[ys, xs] = a[yd, xd]
    return out


DIRECTIONS = ((0, 1), (1, 0), (1, 1), (1, -1))


def depth_steps(points: np.ndarray, relative_jump: float, min_jump_m: float) -> np.ndarray:
    """Pixels beside a depth step to a 4- or diagonal neighbour (H, W) bool: the jump is more
    than ``relative_jump`` x depth and ``min_jump_m``. Both sides of the step are marked."""
    z = points[..., 2]
    out = np.zeros(z.shape, dtype=bool)
    for dy, dx in DIRECTIONS:
        other = _shift(z, dy, dx)
        with np.errstate(invalid="ignore"):
            big = np.abs(other - z) > np.maximum(min_jump_m, relative_jump * np.fmin(z, other))
        out |= big
        out |= _shift(big.astype(np.float64), -dy, -dx) > 0.5
    return out


def concave_bend(points: np.ndarray, step: int, fx: float, max_stretch: float = 3.0) -> np.ndarray:
    """The sharpest concave bend through each pixel (H, W) in degrees, 0 where convex or flat.
    For each of four image directions, the points A, B, C at -step, 0, +step pixels: the bend
    is 180° minus the angle ABC, concave when B lies farther from the camera than the chord AC.
    A plane gives 0 whatever its slant; a bowl's inside a few degrees; a can on a tin 60-90°.
    A direction whose arm BA or BC is over ``max_stretch`` times the surface a pixel step spans
    at B's depth (``fx``: focal length in pixels) crosses a depth discontinuity, not a fold:
    it gives no bend, or every pixel within ``step`` of a silhouette would read as a crease
    (the step cue marks the silhouette itself)."""
    points = points.astype(np.float32)  # (H, W, 3); float32 halves the memory traffic
    best = np.zeros(points.shape[:2], dtype=np.float32)
    ray = points / np.sqrt(np.einsum("hwc,hwc->hw", points, points))[..., None]
    for dy, dx in DIRECTIONS:
        s = step if dy == 0 or dx == 0 else max(1, round(step / np.sqrt(2)))
        span = s * np.hypot(dy, dx) * points[..., 2] / fx  # (H, W) metres a flat arm spans
        limit = (max_stretch * span) ** 2
        a = _shift(points, -dy * s, -dx * s)
        c = _shift(points, dy * s, dx * s)
        ba, bc = a - points, c - points
        la, lc = np.einsum("hwc,hwc->hw", ba, ba), np.einsum("hwc,hwc->hw", bc, bc)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("hwc,hwc->hw", ba, bc) / np.sqrt(la * lc)
            bend = 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            concave = np.einsum("hwc,hwc->hw", points - 0.5 * (a + c), ray) > 0
            on_surface = (la <= limit) & (lc <= limit)
        bend = np.where(concave & on_surface & np.isfinite(bend), bend, 0.0)
        np.maximum(best, bend, out=best)
    return best
