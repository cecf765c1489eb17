"""Which proposals are objects on the work surface: each must stand on the table, or rest on
another object that does (a can on a tin, a shaker in a bowl); it must rise above the table's
noise, differ from the table where it is low, and be of a size a hand could move. What floats
(an arm reaching over from behind the table) or is as large as furniture (a bin's wall, a
shelf) is not reported."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ...frames import RGBDFrame
from ..image_boxes import widen
from ..tabletop import TabletopConfig, base_out_of_view, colour_contrast
from .support import WorkSurface


@dataclass(frozen=True)
class VerifyConfig:
    """What the tabletop segmenter does not decide; the base, height and contrast thresholds
    are the :class:`TabletopConfig`'s, shared by both segmenters, except the height under
    which an object must differ from the table in colour."""

    rest_gap_m: float = 0.02  # a resting object's base is this close to its support's points
    max_extent_m: float = 0.6  # wider than this along the table: furniture, not an object
    # an object lower than this must differ in colour from the table around it (RGB
    # contrast at least the table config's min_contrast): measured on OSD learn and the
    # annotated frames, every region 2-4 cm high was either an object with contrast 77-147
    # or the table itself at 6.6-9.3 (a patch by tabletop_06's back edge, a chair's edge
    # behind tabletop_04's table), which the tabletop segmenter's 2 cm let through
    low_object_m: float = 0.04


def _extent_along_table(points: np.ndarray, normal: np.ndarray) -> float:
    flat = points - np.outer(points @ normal, normal)
    lo, hi = np.percentile(flat, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))


def verify_objects(
    labels: np.ndarray,
    area: np.ndarray,
    points: np.ndarray,
    surface: WorkSurface,
    frame: RGBDFrame,
    table: TabletopConfig = TabletopConfig(),
    config: VerifyConfig = VerifyConfig(),
) -> list[np.ndarray]:
    """Masks (H, W) bool of the regions of ``labels`` (1..n) that are objects, in label
    order. ``area`` (H, W) bool: the pixels standing above the table's noise; a region is
    judged by its own such pixels, not by those it took in (a bowl's floor, missing depth at
    its edges), or a box floating over the table would stand on the table pixels grown into
    its mask. ``points``: (H, W, 3) organised, NaN where depth is missing. A low object must
    differ in colour from the table around it: a low patch that looks like the table is its
    depth noise (dark or shiny spots)."""
    n = int(labels.max())
    boxes = ndimage.find_objects(labels)
    standing = np.zeros(n + 1, dtype=bool)
    plausible = np.zeros(n + 1, dtype=bool)
    for k in range(1, n + 1):
        box = boxes[k - 1]
        if box is None:
            continue
        m = (labels[box] == k) & area[box]
        hk = surface.height[box][m]
        ok = np.isfinite(hk)
        if ok.sum() < table.min_base_points:
            continue
        pk = points[box][m][ok]
        zmed = float(np.median(pk[:, 2]))
        min_top = max(table.min_top_height_m, 4.0 * table.noise_per_m2 * zmed * zmed)
        top = float(np.percentile(hk[ok], 95))
        if top < min_top:
            continue
        if _extent_along_table(pk, surface.plane.normal) > config.max_extent_m:
            continue
        if top < config.low_object_m:
            mask = np.zeros(labels.shape, dtype=bool)
            mask[box] = labels[box] == k
            if colour_contrast(frame.color, mask) < table.min_contrast:
                continue
        plausible[k] = True
        base = (hk < table.max_base_height_m) & surface.over_table[box][m]
        # or its base is below the image's edge (the table under it is out of view), which a
        # floating object's is not
        standing[k] = int(base.sum()) >= table.min_base_points or base_out_of_view(
            pk, hk[ok], surface.plane, frame
        )
    # resting on a standing object, or on one that rests in turn: one pass per level of stacking
    supported = standing.copy()
    for _ in range(3):
        for k in map(int, np.flatnonzero(plausible & ~supported)):
            supported[k] = _rests_on_neighbour(
                k, labels, area, boxes, points, surface, supported, config
            )
    return [labels == k for k in range(1, n + 1) if supported[k] and plausible[k]]


def _rests_on_neighbour(
    k: int,
    labels: np.ndarray,
    area: np.ndarray,
    boxes: list,
    points: np.ndarray,
    surface: WorkSurface,
    supported: np.ndarray,
    config: VerifyConfig,
) -> bool:
    """Do the lowest tenth of region k's own points (of ``area``) lie within ``rest_gap_m`` of
    a supported neighbour's points (median nearest distance)?"""
    box = widen(boxes[k - 1], 8, labels.shape)
    lab = labels[box]
    m = lab == k
    hk = surface.height[box][m & area[box]]
    ok = np.isfinite(hk)
    low = points[box][m & area[box]][ok & (hk <= np.percentile(hk[ok], 10))]
    ring = ndimage.binary_dilation(m, iterations=6) & ~m
    for j in np.unique(lab[ring]):
        if j == 0 or j == k or not supported[j]:
            continue
        jbox = boxes[j - 1]
        other = points[jbox][(labels[jbox] == j) & area[jbox]]
        other = other[np.isfinite(other[:, 2])]
        if len(other) == 0:
            continue
        d, _ = cKDTree(other).query(low, k=1)
        if float(np.median(d)) <= config.rest_gap_m:
            return True
    return False
