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


def concave_bend(
    points: np.ndarray,
    step: int,
    fx: float,
    max_stretch: float = 3.0,
    where: np.ndarray | None = None,
) -> np.ndarray:
    """The sharpest concave bend through each pixel (H, W) in degrees, 0 where convex or flat.
    For each of four image directions, the points A, B, C at -step, 0, +step pixels: the bend
    is 180° minus the angle ABC, concave when B lies farther from the camera than the chord AC.
    A plane gives 0 whatever its slant; a bowl's inside a few degrees; a can on a tin 60-90°.
    A direction whose arm BA or BC is over ``max_stretch`` times the surface a pixel step spans
    at B's depth (``fx``: focal length in pixels) crosses a depth discontinuity, not a fold:
    it gives no bend, or every pixel within ``step`` of a silhouette would read as a crease
    (the step cue marks the silhouette itself).

    ``where`` (H, W) bool: the pixels to measure (0 elsewhere). The segmenter needs the bend
    only on the objects, a tenth to two fifths of the box around them on the real frames."""
    h, w = points.shape[:2]
    rows, cols = np.nonzero(np.ones((h, w), dtype=bool) if where is None else where)
    best = np.zeros((h, w), dtype=np.float32)
    if len(rows) == 0:
        return best
    # float32 halves the memory traffic; NaN padding: an arm past the border has no point
    pad = step
    padded = np.pad(points.astype(np.float32), ((pad, pad), (pad, pad), (0, 0)),
                    constant_values=np.nan)  # fmt: skip
    rows, cols = rows + pad, cols + pad
    b = padded[rows, cols]  # (P, 3)
    ray = b / np.sqrt(np.einsum("pc,pc->p", b, b))[:, None]
    out = np.zeros(len(rows), dtype=np.float32)
    for dy, dx in DIRECTIONS:
        s = step if dy == 0 or dx == 0 else max(1, round(step / np.sqrt(2)))
        span = s * np.hypot(dy, dx) * b[:, 2] / fx  # (P,) metres a flat arm spans
        limit = (max_stretch * span) ** 2
        a = padded[rows - dy * s, cols - dx * s]
        c = padded[rows + dy * s, cols + dx * s]
        ba, bc = a - b, c - b
        la, lc = np.einsum("pc,pc->p", ba, ba), np.einsum("pc,pc->p", bc, bc)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("pc,pc->p", ba, bc) / np.sqrt(la * lc)
            bend = 180.0 - np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            concave = np.einsum("pc,pc->p", b - 0.5 * (a + c), ray) > 0
            on_surface = (la <= limit) & (lc <= limit)
        bend = np.where(concave & on_surface & np.isfinite(bend), bend, 0.0)
        np.maximum(out, bend, out=out)
    best[rows - pad, cols - pad] = out
    return best
