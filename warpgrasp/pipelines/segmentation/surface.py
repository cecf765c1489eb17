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
    # a plain median where the whole window has depth, the raw reading elsewhere: one ndimage
    # call (a median over valid neighbours only, through generic_filter, is far slower)
    med = ndimage.median_filter(depth_m.astype(np.float32), size=size)
    full = ndimage.minimum_filter(valid.astype(np.uint8), size=size).astype(bool)
    return np.where(full, med, depth_m)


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
