"""Boxes around masks, as the (row, column) slices ``ndimage.find_objects`` gives: work done
in a mask's box instead of the whole image (an object covers a few percent of a frame)."""

from __future__ import annotations

import numpy as np


def widen(box: tuple[slice, slice], pad: int, shape: tuple[int, ...]) -> tuple[slice, slice]:
    """``box`` widened by ``pad`` and clipped to an image of ``shape``."""
    return (
        slice(max(0, box[0].start - pad), min(shape[0], box[0].stop + pad)),
        slice(max(0, box[1].start - pad), min(shape[1], box[1].stop + pad)),
    )


def box_of(mask: np.ndarray, pad: int = 0) -> tuple[slice, slice]:
    """The box around the pixels of ``mask`` (H, W) bool (not empty), widened by ``pad`` and
    clipped to the image. (Two ``any`` reductions: several times faster than ``nonzero``.)"""
    ys = np.flatnonzero(mask.any(1))
    xs = np.flatnonzero(mask.any(0))
    return widen((slice(ys[0], ys[-1] + 1), slice(xs[0], xs[-1] + 1)), pad, mask.shape)
