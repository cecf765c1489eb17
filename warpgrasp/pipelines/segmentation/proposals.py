"""Object proposals: the pixels standing above the table, cut along the boundary cues, as
connected regions; then every uncut pixel of the object area (the cut lines themselves, pixels
with no depth inside an object, a bowl's floor) given to the region it belongs to."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..image_boxes import box_of


def seed_regions(
    area: np.ndarray, cuts: np.ndarray, min_pixels: int, erode_px: int = 0
) -> np.ndarray:
    """Connected regions of ``area & ~cuts``, first eroded by ``erode_px`` so that a bridge a
    few pixels wide (a gap in a cut line) does not join two objects, with at least
    ``min_pixels`` pixels, labelled 1..n largest first, 0 elsewhere (H, W) int32."""
    inner = area & ~cuts
    if erode_px > 0:
        inner = ndimage.binary_erosion(inner, iterations=erode_px)
    lab, _ = ndimage.label(inner)
    lab[np.bincount(lab.ravel())[lab] < min_pixels] = 0
    return renumber(lab)


def renumber(labels: np.ndarray) -> np.ndarray:
    """Labels 1..n by size, largest first; 0 stays 0. (A bincount, not np.unique, which sorts
    every pixel: 20 ms a call at 640x480.)"""
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    present = np.flatnonzero(sizes)
    order = present[np.argsort(-sizes[present], kind="stable")]
    relabel = np.zeros(len(sizes), dtype=np.int32)
    relabel[order] = np.arange(1, len(order) + 1)
    return relabel[labels]


def grow_regions(labels: np.ndarray, into: np.ndarray, max_px: float) -> np.ndarray:
    """Give each pixel of ``into`` (H, W) bool that has no label the label of the nearest
    labelled pixel within ``max_px`` pixels (H, W) int32. Pixels already labelled keep theirs."""
    labelled = labels > 0
    if not labelled.any():
        return labels
    # the distance transform runs in the box that holds every labelled pixel and every pixel
    # that can take a label (the nearest labels are the same: none lies outside it); on the
    # whole 640x480 image it cost 34 ms a call, most of it on pixels nothing reaches
    if np.isfinite(max_px):
        near = np.zeros_like(into)
        reach = box_of(labelled, int(np.ceil(max_px)))
        near[reach] = into[reach]
    else:
        near = into
    box = box_of(labelled | near)
    crop = labels[box]
    dist, (iy, ix) = ndimage.distance_transform_edt(crop == 0, return_indices=True)
    take = (crop == 0) & into[box] & (dist <= max_px)
    out = labels.astype(np.int32)  # a copy
    out[box] = np.where(take, crop[iy, ix], crop)
    return out


def fill_enclosed(labels: np.ndarray) -> np.ndarray:
    """Unlabelled pixels that one region closes in on the left, the right and from above in
    the image join it: a bowl's or cup's floor, which stands within the table's noise and
    whose ring the camera sees open at the front, where the wall is low; a patch without depth
    on a can. (Held by another region, a pixel stays; the gap between a mug's handle and its
    body is filled too, a few pixels the masks of unseen-object benchmarks leave out.)"""
    out = labels.copy()
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        region = labels[box] == k
        left = np.maximum.accumulate(region, axis=1)
        right = np.maximum.accumulate(region[:, ::-1], axis=1)[:, ::-1]
        above = np.maximum.accumulate(region, axis=0)
        enclosed = left & right & above & ~region & (labels[box] == 0)
        out[box][enclosed] = k
    return out
