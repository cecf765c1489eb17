"""Axis-aligned boxes of point arrays (N, 3), column by column.

Why: numpy reduces an (N, 3) array over its short axis, or compares it with a (3,) corner,
with an inner loop three elements long per row; the same done on each column's contiguous
run is 10-15 times faster (6,000 points: ``points.min(0)`` 172 us against 12, the box test
``((p >= lo) & (p <= hi)).all(axis=1)`` 167 us against 24, measured). The placement's
contact checks and the ICP region do these several times a request.
"""

from __future__ import annotations

import numpy as np


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest box (lo (3,), hi (3,)) holding points (N>=1, 3)."""
    cols = [points[:, i] for i in range(points.shape[1])]
    return np.array([c.min() for c in cols]), np.array([c.max() for c in cols])


def inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Which points (N, 3) lie in the box [lo, hi], faces included (N,) bool."""
    keep = (points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0])
    for i in range(1, points.shape[1]):
        keep &= (points[:, i] >= lo[i]) & (points[:, i] <= hi[i])
    return keep
