"""The table a mask spreads onto at its rim, given back to the table.

A stereo camera (the D435) fattens near edges: for several pixels around an object the table's
depth is pulled towards the object's, so those pixels stand a few millimetres to centimetres
above the plane and the proposals take them in. On the annotated real frames that rim was 5-15 %
of a cup's mask (tabletop_06: 1,085 of a translucent cup's 7,792 pixels lay below 1 cm), and
its points, on the table, are what the shape fit then misses. Depth cannot tell the rim from an
object's own base, which is as low; colour can: a rim pixel looks like the table around the
object, not like the object. Only pixels near the mask's outline and low above the table are
judged, so an object's inside and its upper parts are never touched, whatever their colour.

Measured on OSD learn (real Kinect frames with ground truth, 45 scenes): overlap precision
0.930 -> 0.960, recall 0.940 -> 0.927, F 0.930 -> 0.939, boundary F 0.735 -> 0.782; on our
rendered clutter F 0.923 -> 0.927 (640x480) and 0.906 -> 0.908 (1280x720); 15-60 ms a frame.
The D435's rim reached 5 cm up a cup's side on tabletop_06, hence ``low_m``; OSD alone would
have chosen 1.5-2 cm (F 0.942 against 0.940), its Kinect fattening less."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..image_boxes import box_of


@dataclass(frozen=True)
class RimConfig:
    band_px: float = 10.0  # judged: mask pixels this close to the outline (640x480) ...
    low_m: float = 0.04  # ... and lower than this above the table
    ring_px: float = 8.0  # the table's colours: unclaimed table pixels this close outside
    samples: int = 200  # colours drawn from the table ring and from the object's body
    # a rim pixel goes back to the table when its colour is this much nearer the table's
    # than any of the object's (1: simply nearer)
    ratio: float = 1.0
    # the object's colours at a median RGB distance under this from the table's: the object
    # looks like the table (measured on OSD learn: F 0.938-0.939 at 0, 12 and 25)
    min_contrast: float = 12.0
    min_table_px: int = 30  # fewer table pixels around than this: the table is not known
    min_body_px: int = 100  # fewer sure object pixels: the object's colours are not known


def trim_table_rims(
    masks: list[np.ndarray],
    color: np.ndarray,
    height: np.ndarray,
    noise_floor: np.ndarray,
    config: RimConfig = RimConfig(),
    px: float = 1.0,
    seed: int = 0,
) -> list[np.ndarray]:
    """``masks`` (each (H, W) bool) without the table-coloured pixels at their rims.
    ``height`` (H, W) metres above the table (NaN: no depth), ``noise_floor`` (H, W) the
    height under which a pixel is the table's noise; ``px`` the image width over 640."""
    if not masks:
        return []
    band = max(1, round(config.band_px * px))
    ring_px = max(1, round(config.ring_px * px))
    claimed = np.logical_or.reduce(masks)
    with np.errstate(invalid="ignore"):
        table = ~claimed & (np.abs(height) <= noise_floor)  # NaN heights: neither
        low = ~(height >= config.low_m)  # NaN heights count as low: no depth to keep them
    rng = np.random.default_rng(seed)
    out = []
    for mask in masks:
        if not mask.any():
            out.append(mask)
            continue
        box = box_of(mask, band + ring_px)
        m = mask[box]
        rim = m & low[box]
        if rim.any():
            # near the outline: outside the mask eroded by the band (taxicab distance; the
            # image's edge is no outline, and holes, a bowl's floor without depth, are inside)
            core = ndimage.binary_erosion(_filled(m), iterations=band, border_value=1)
            rim &= ~core
        if not rim.any():
            out.append(mask)
            continue
        ring = table[box] & ndimage.binary_dilation(m, iterations=ring_px) & ~m
        # the object's colours: what is not judged. (Its upper parts alone lost an object's own
        # shaded base on our rendered clutter: recall 0.935 -> 0.919; a rim wider than the
        # band then lends the object some of the table's colours: see the tests.)
        body = m & ~rim
        if ring.sum() < config.min_table_px or body.sum() < config.min_body_px:
            out.append(mask)
            continue
        c = color[box]
        table_rgb = c[_some(ring, config.samples, rng)]
        body_rgb = c[_some(body, config.samples, rng)]
        table_colours = cKDTree(table_rgb.astype(np.float64))
        if np.median(table_colours.query(body_rgb)[0]) < config.min_contrast:
            out.append(mask)  # an object the table's colour: its rim cannot be told apart
            continue
        back = _nearer(c[rim], table_colours, body_rgb, config.ratio)  # (R,) rim: table?
        if not back.any():
            out.append(mask)
            continue
        trimmed = mask.copy()
        ys, xs = np.nonzero(rim)
        trimmed[ys[back] + box[0].start, xs[back] + box[1].start] = False
        out.append(trimmed)
    return out


def _filled(mask: np.ndarray) -> np.ndarray:
    """``mask`` with its holes filled: what of the rest touches no edge of the box. (By
    labelling: ``ndimage.binary_fill_holes`` dilates from the edges until nothing changes,
    measured 2-4 ms a mask here, half of this module's time.)"""
    rest, _ = ndimage.label(~mask)
    edges = np.concatenate([rest[0], rest[-1], rest[:, 0], rest[:, -1]])
    return mask | ~np.isin(rest, edges[edges > 0])


def _some(where: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """``count`` of the pixels of ``where`` (2-D bool), drawn with repeats: (rows, cols)."""
    flat = np.flatnonzero(where)
    if len(flat) > count:
        flat = flat[rng.integers(0, len(flat), count)]  # repeats change nothing
    return np.unravel_index(flat, where.shape)


def _nearer(colours: np.ndarray, table: cKDTree, body: np.ndarray, ratio: float) -> np.ndarray:
    """Which of ``colours`` (N, 3) RGB are ``ratio`` times nearer the table's (a tree of them)
    than the object's (B, 3), by the RGB distance to the nearest of each: a nearest-neighbour
    colour model that takes a printed box's or a table's several colours as they are, where
    one mean colour would not. Colours are looked up once per 8-level RGB cell (a rim of
    thousands of pixels holds a few hundred cells; a cell's centre is within 4 levels of its
    pixels)."""
    cells = np.asarray(colours, dtype=np.int32) >> 3  # (N, 3) 32 levels per channel
    keys = (cells[:, 0] << 10) | (cells[:, 1] << 5) | cells[:, 2]
    unique, where = np.unique(keys, return_inverse=True)
    query = np.stack([unique >> 10, (unique >> 5) & 31, unique & 31], 1) * 8.0 + 4.0
    d_table = table.query(query)[0]
    d_body = cKDTree(np.asarray(body, np.float64)).query(query)[0]
    return (d_table * ratio < d_body)[where]
