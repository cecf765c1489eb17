"""Objects standing on objects: a can on a tin, an eraser on a box. Where the upper object
meets the lower one's top face the crease between them is often broken (missing depth at the
upper object's silhouette, a rim rounded by the sensor), and the two come out of the proposals
as one region. What gives them away is the lower object's top: seen from above, a horizontal
face shows as many pixels at one height (a peak in the region's height histogram), and above
that height the region goes on for a few centimetres more. One object has either no such face
part-way up (a bottle's or a drill's sides change gradually) or nothing rising far above its
top face (a box, a mug's rim, a brick's studs).

Objects standing in others (a shaker in a bowl) are kept apart by the merging stage
(merging.stands_in); what the regions grown around such an object took of its container (the
floor around its foot, the wall behind it) is given back here (``trim_contained``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .merging import MergeConfig, adjacency, inside_footprint, stands_in


@dataclass(frozen=True)
class StackingConfig:
    bin_m: float = 0.01  # the height window a face's pixels fall in
    min_face_height_m: float = 0.03  # a support face stands at least this high (not the table)
    # a face: its window holds this many times the pixels of the windows 1.5 bins below and
    # above it (the lower object's sides, the upper one's)
    face_peak_ratio: float = 2.0
    min_face_px: int = 400  # ... and at least this many pixels (640x480)
    min_rise_m: float = 0.02  # what stands on the face rises at least this far above it
    min_upper_px: int = 400  # ... with at least this many pixels (640x480)
    # ... and this share of the region: a ledge's worth of pixels above a face part-way up
    # one object (a drill's body over its battery) is a feature of it, not a thing put on it
    min_upper_share: float = 0.15
    footprint_margin_m: float = 0.005  # an upper object's pixels lie within its footprint


def _support_face(h: np.ndarray, config: StackingConfig, px2: float) -> float | None:
    """The height of the top of the region's support face part-way up (see the module), or
    None. ``h`` (N,) heights of the region's pixels. The histogram is read through a window
    ``bin_m`` wide sliding in quarter steps: a face tilted or noisy by a few millimetres
    spreads over two fixed bins (the spam tin's top in tabletop_02 did)."""
    step = config.bin_m / 4
    top = float(np.percentile(h, 98))
    fine, edges = np.histogram(h, bins=np.arange(0.0, top + step, step))
    window = np.convolve(fine, np.ones(4, dtype=np.int64), mode="valid")  # [j, j + 4)
    gap = 6  # the windows compared start 1.5 bins below and above
    for j in range(gap, len(window) - gap):
        lo = edges[j]
        count = window[j]
        if lo < config.min_face_height_m or count < config.min_face_px * px2:
            continue
        if count < window[max(0, j - 4) : j + 5].max():
            continue  # not the window's best position
        if count < config.face_peak_ratio * max(window[j - gap], window[j + gap]):
            continue
        face = lo + config.bin_m
        above = h > face + config.min_rise_m
        if above.sum() < max(config.min_upper_px * px2, config.min_upper_share * len(h)):
            continue
        return face
    return None


def split_stacked(
    labels: np.ndarray,
    height: np.ndarray,
    planar: np.ndarray,
    config: StackingConfig = StackingConfig(),
    px: float = 1.0,
) -> np.ndarray:
    """Labels (H, W) with each region that holds an object standing on another split in two
    (the new label after the existing ones). ``height`` (H, W) above the table, ``planar``
    (H, W, 2) positions along it (NaN unknown); ``px``: the image's width over 640. The upper
    object is what rises clearly above the face, and every pixel of the region above the face
    within its footprint on the table; the rest (the face, the lower object's sides) is the
    lower object."""
    out = labels.copy()
    nxt = int(labels.max()) + 1
    px2 = px * px
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        region = labels[box] == k
        h, xy = height[box], planar[box]
        known = region & np.isfinite(h)
        if known.sum() < (config.min_face_px + config.min_upper_px) * px2:
            continue
        face = _support_face(h[known], config, px2)
        if face is None:
            continue
        with np.errstate(invalid="ignore"):
            clear = known & (h > face + config.min_rise_m)
            over = known & (h > face)
        # the upper object: one connected piece rising clear of the face (the largest)
        pieces, n = ndimage.label(clear)
        if n == 0:
            continue
        sizes = np.bincount(pieces.ravel())[1:]
        core = pieces == 1 + int(np.argmax(sizes))
        if core.sum() < config.min_upper_px * px2:
            continue
        # pixels just above the face: the upper object's where they lie within its footprint
        cand = over & ~core
        upper = core.copy()
        if cand.any():
            inside = inside_footprint(xy[cand], xy[core][::4], config.footprint_margin_m)
            upper[cand] = inside
        # pixels without height (its missing depth) follow their nearest neighbour with one
        unknown = region & ~known
        if unknown.any():
            _, (iy, ix) = ndimage.distance_transform_edt(~known, return_indices=True)
            upper[unknown] = upper[iy, ix][unknown]
        sub = out[box]
        sub[region & upper] = nxt
        nxt += 1
    return out


def trim_contained(
    labels: np.ndarray,
    height: np.ndarray,
    planar: np.ndarray,
    config: MergeConfig = MergeConfig(),
    margin_m: float = 0.005,
) -> np.ndarray:
    """Labels (H, W) with each region that stands in a round container (merging.stands_in, of
    a region it touches) cut to its own footprint: the footprint on the table of its pixels
    that rise clear of the container's rim (grown by ``margin_m``) holds the object, the rest
    of the region is the container's. Why: the regions grow to touch their neighbours, and a
    shaker standing in a bowl (tabletop_02) took in the bowl's floor around its foot and the
    back wall behind its top: 79 mm wide where it is 40."""
    out = labels.copy()
    pairs = adjacency(labels)
    if not pairs:
        return out
    boxes = ndimage.find_objects(labels)
    xy: dict[int, np.ndarray] = {}
    hs: dict[int, np.ndarray] = {}
    for k in {k for pair in pairs for k in pair}:
        box = boxes[k - 1]
        region = labels[box] == k
        hk, pk = height[box][region], planar[box][region]
        ok = np.isfinite(hk)
        hs[k], xy[k] = hk[ok][::4], pk[ok][::4]
    for a, b in pairs:
        for inner, wall in ((a, b), (b, a)):
            if not stands_in(inner, wall, xy, hs, config):
                continue
            rim = float(np.percentile(hs[wall], 95))
            box = boxes[inner - 1]
            region = out[box] == inner
            h, pl = height[box], planar[box]
            with np.errstate(invalid="ignore"):
                clear = region & (h > rim + config.contained_rise_m / 2)
            if clear.sum() < 10:
                continue
            known = region & np.isfinite(h)
            keep = inside_footprint(pl[known], pl[clear], margin_m)
            given = np.zeros_like(region)
            given[known] = ~keep
            out[box][given] = wall
    return out
