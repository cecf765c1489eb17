"""Mask operations done in the box around a mask: the same pixels as on the whole image, at
the cost of the box (an object covers a few percent of a 640x480 frame)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..image_boxes import box_of


def dilate(mask: np.ndarray, iterations: int) -> np.ndarray:
    """``ndimage.binary_dilation(mask, iterations=iterations)`` (H, W) bool, computed in the
    mask's box widened by ``iterations`` (nothing farther can change). Measured before: the
    occlusion stage's dilations, each over the box of all the objects, 61 ms a frame on the
    six annotated real frames."""
    out = np.zeros_like(mask, dtype=bool)
    if iterations < 1 or not mask.any():
        out[...] = mask
        return out
    box = box_of(mask, iterations)
    out[box] = ndimage.binary_dilation(mask[box], iterations=iterations)
    return out
