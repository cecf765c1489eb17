"""Mask operations done in the box around a mask: the same pixels as on the whole image, at
the cost of the box (an object covers a few percent of a 640x480 frame)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def widen(box: tuple[slice, slice], pad: int, shape: tuple[int, ...]) -> tuple[slice, slice]:
    """``box`` (row and column slices, as ``ndimage.find_objects`` gives) widened by ``pad``
    and clipped to an image of ``shape``."""
    return (
        slice(max(0, box[0].start - pad), min(shape[0], box[0].stop + pad)),
        slice(max(0, box[1].start - pad), min(shape[1], box[1].stop + pad)),
    )


def box_of(mask: np.ndarray, pad: int = 0) -> tuple[slice, slice]:
    """The box around the pixels of ``mask`` (H, W) bool (not empty), widened by ``pad`` and
    clipped to the image."""
    ys = np.flatnonzero(mask.any(1))
    xs = np.flatnonzero(mask.any(0))
    return widen((slice(ys[0], ys[-1] + 1), slice(xs[0], xs[-1] + 1)), pad, mask.shape)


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
