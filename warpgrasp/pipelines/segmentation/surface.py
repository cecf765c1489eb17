"""The frame as an organised surface: one 3-D point per pixel (NaN where depth is missing),
lightly smoothed so that second differences over a centimetre measure shape, not sensor noise."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ...frames import CameraIntrinsics


def smooth_depth(depth_m: np.ndarray, size: int = 5) -> np.ndarray:
    """A median over valid neighbours only (H, W); missing pixels (0) stay missing. A median
    keeps depth steps sharp, where a mean would blur two objects' depths into a slope."""
    valid = depth_m > 0
    # a plain median where the whole window has depth, the raw reading elsewhere (a median
    # over valid neighbours only, through generic_filter, is far slower)
    med = median_filter(depth_m.astype(np.float32), size)
    full = ndimage.minimum_filter(valid.astype(np.uint8), size=size).astype(bool)
    return np.where(full, med, depth_m)


def median_filter(image: np.ndarray, size: int) -> np.ndarray:
    """``ndimage.median_filter(image, size)`` (its default border, mirrored with the edge
    pixel repeated), the same values, in half the time: one partition of the size² shifted
    copies (measured on a 587x431 crop: 96 ms against 201 ms; rank_filter was the largest
    single cost of the clutter segmenter)."""
    if size % 2 == 0 or size < 1 or image.ndim != 2 or min(image.shape) <= size:
        return ndimage.median_filter(image, size=size)
    r = size // 2
    padded = np.pad(image, r, mode="symmetric")
    h, w = image.shape
    shifted = np.stack([padded[i : i + h, j : j + w] for i in range(size) for j in range(size)])
    return np.partition(shifted, size * size // 2, axis=0)[size * size // 2]  # (H, W)


def organised_points(
    depth_m: np.ndarray, camera: CameraIntrinsics, offset: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """(H, W, 3) camera-frame points, NaN where depth is 0. ``offset``: the (row, column) of
    ``depth_m``'s first pixel when it is a crop of the image."""
    h, w = depth_m.shape
    u = (np.arange(w, dtype=np.float64) + offset[1] - camera.cx) / camera.fx
    v = (np.arange(h, dtype=np.float64) + offset[0] - camera.cy) / camera.fy
    z = np.where(depth_m > 0, depth_m, np.nan)
    return np.stack([u[None, :] * z, v[:, None] * z, z], axis=-1)


def pixel_baseline(z: np.ndarray, camera: CameraIntrinsics, metres: float) -> int:
    """How many pixels span ``metres`` at the median depth ``z`` of the scene (at least 2)."""
    zm = float(np.nanmedian(z)) if np.isfinite(z).any() else 1.0
    return max(2, round(metres * camera.fx / zm))
