"""A weight-free segmenter for cluttered tables, the default without a detector
(``WARPGRASP_GEOMETRIC_SEGMENTER=tabletop`` picks the earlier DBSCAN split, which merges
touching objects). Its parts, in order:

- ``support``: the table's plane and how high each pixel stands above it;
- ``surface`` and ``boundaries``: the frame as an organised surface, and where objects meet
  (depth steps, concave creases);
- ``proposals``: regions of what stands on the table, cut along those boundaries;
- ``merging``: parts of one object joined (a bowl's inside, a mug's handle);
- ``stacking``: an object standing on another, left joined to it, split at its support face;
  one standing in a container given back what its region took of the container;
- ``verification``: only what stands on the table, or rests on what does, is an object;
- ``occlusion``: the pieces of one object that another hides the middle of, joined;
- ``rims``: the table a mask spreads onto at its outline (a stereo camera's fattened edges),
  given back by colour;
- ``metrics``: the unseen-object segmentation protocol, for the benchmarks and tests;
- ``masks``: mask operations done in the box around a mask (the whole image's result).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ...frames import RGBDFrame
from ..tabletop import SupportPlane, TabletopConfig, find_support_plane, flat_objects
from .boundaries import concave_bend, depth_steps
from .merging import MergeConfig, join_flat_bases, merge_parts, relabel_like
from .occlusion import OcclusionConfig, join_occluded
from .proposals import fill_enclosed, grow_regions, seed_regions
from .rims import RimConfig, trim_table_rims
from .stacking import StackingConfig, split_stacked, trim_contained
from .support import find_work_surface
from .surface import organised_points, pixel_baseline, smooth_depth
from .verification import VerifyConfig, verify_objects


@dataclass(frozen=True)
class ClutterConfig:
    table: TabletopConfig = field(default_factory=TabletopConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    stacking: StackingConfig = field(default_factory=StackingConfig)
    rims: RimConfig | None = field(default_factory=RimConfig)  # None: masks keep their rims
    smooth_px: int = 5  # median window before the boundary cues
    crease_baseline_m: float = 0.01  # the bend is measured over this much surface
    crease_deg: float = 35.0  # a concave bend sharper than this separates two objects
    step_relative: float = 0.03  # a depth step of this share of the depth separates two objects
    step_min_m: float = 0.01
    seed_erode_px: int = 2  # seeds shrink by this much before labelling (640x480)
    grow_px: float = 6.0  # cut lines and missing pixels join a region this close (640x480)
    refill_reach: float = 3.0  # after merging, pixels above the table this many reaches away
    # wider frames are segmented at every n-th pixel, n making them at most this wide: the cues
    # need no more (measured on the 1280x720 frames, real and rendered: see bench/segmentation)
    max_width_px: int = 640


@dataclass
class ClutterSegmentation:
    plane: SupportPlane | None
    masks: list[np.ndarray]  # per object (H, W) bool


def segment_clutter(
    frame: RGBDFrame, config: ClutterConfig = ClutterConfig()
) -> ClutterSegmentation:
    """Object masks of everything standing on the table, on another object, or lying flat.
    A frame over ``config.max_width_px`` wide is segmented at a whole fraction of its size
    and the masks scaled back (see ``ClutterConfig.max_width_px``)."""
    factor = int(np.ceil(frame.camera.width / config.max_width_px))
    if factor <= 1:
        return _segment(frame, config)
    # the plane from every pixel: RANSAC's choice between a bin's floor and its walls is
    # close, and the sampled points alone tipped it to a wall on bin_sequence/000
    raw = organised_points(frame.depth_m, frame.camera).reshape(-1, 3)
    valid = np.isfinite(raw[:, 2]) & (raw[:, 2] <= config.table.max_depth_m)
    plane = find_support_plane(raw[valid], config.table) if valid.sum() >= 100 else None
    if plane is None:
        return ClutterSegmentation(None, [])
    small = _every_nth_pixel(frame, factor)
    seg = _segment(small, config, plane)
    h, w = frame.depth.shape
    rows, cols = np.arange(h) // factor, np.arange(w) // factor  # pixel n*u+k came from u
    return ClutterSegmentation(seg.plane, [m[rows][:, cols] for m in seg.masks])


def _every_nth_pixel(frame: RGBDFrame, n: int) -> RGBDFrame:
    """The frame sampled at every ``n``-th pixel (measured depths, none averaged across an
    edge), with the intrinsics that sampling implies (pixel n*u of the frame is pixel u)."""
    depth = frame.depth[::n, ::n]
    cam = replace(
        frame.camera,
        width=depth.shape[1],
        height=depth.shape[0],
        fx=frame.camera.fx / n,
        fy=frame.camera.fy / n,
        cx=frame.camera.cx / n,
        cy=frame.camera.cy / n,
    )
    return RGBDFrame(np.ascontiguousarray(frame.color[::n, ::n]), np.ascontiguousarray(depth), cam)


def _segment(
    frame: RGBDFrame, config: ClutterConfig, plane: SupportPlane | None = None
) -> ClutterSegmentation:
    h, w = frame.depth.shape
    px = w / 640.0  # pixel sizes are set for 640x480 and scale with the image
    raw = organised_points(frame.depth_m, frame.camera)
    surface = find_work_surface(raw, config.table, plane)
    if surface is None:
        return ClutterSegmentation(None, [])
    height = surface.height
    with np.errstate(invalid="ignore"):
        area = (
            (height > surface.noise_floor)
            & (height < config.table.max_height_m)
            & surface.near_table
        )
    cuts = np.zeros_like(area)
    step = 2
    if area.any():
        # the cues only matter where objects are: computed in the box around them
        ys, xs = np.nonzero(area)
        pad = 16
        box = (
            slice(max(0, ys.min() - pad), min(h, ys.max() + pad + 1)),
            slice(max(0, xs.min() - pad), min(w, xs.max() + pad + 1)),
        )
        depth = smooth_depth(frame.depth_m[box], config.smooth_px)
        smooth = organised_points(depth, frame.camera, offset=(box[0].start, box[1].start))
        step = pixel_baseline(smooth[..., 2][area[box]], frame.camera, config.crease_baseline_m)
        cuts[box] = depth_steps(smooth, config.step_relative, config.step_min_m)
        # the bend only where objects are: cuts elsewhere are never read (seed_regions)
        bend = concave_bend(smooth, step, frame.camera.fx, where=area[box])
        cuts[box] |= bend > config.crease_deg
    min_px = round(config.merge.min_object_px * px * px)
    labels = seed_regions(area, cuts, min_px // 3, max(1, round(config.seed_erode_px * px)))
    missing = frame.depth == 0
    reach = max(config.grow_px * px, float(step))  # a crease band is as wide as its baseline
    labels = grow_regions(labels, area | missing, reach)
    grown = labels > 0  # what regions hold before enclosed pixels (a floor, a handle's loop) join
    labels = fill_enclosed(labels)
    # which regions join is judged where every pixel above the table belongs to its nearest
    # region (two regions with only unclaimed object pixels between them touch); the masks
    # keep the extent grown above
    touching = grow_regions(labels, area, np.inf)
    joined = merge_parts(
        touching,
        frame.color,
        height,
        surface.over_table,
        surface.planar,
        config.merge,
        min_px,
        core=grown,
    )
    labels = relabel_like(labels, joined)
    # whole objects now: what they still miss of themselves above the table (a cup's inner
    # wall beside the rim, cut by creases on every side and out of the first reach) is theirs
    labels = grow_regions(labels, area, config.refill_reach * reach)
    labels = split_stacked(labels, height, surface.planar, config.stacking, px)
    labels = trim_contained(labels, height, surface.planar, config.merge)
    masks = verify_objects(labels, area, raw, surface, frame, config.table, config.verify)
    masks = join_occluded(masks, raw, height, surface.planar, frame.color, config.occlusion)
    if config.rims is not None:
        masks = trim_table_rims(masks, frame.color, height, surface.noise_floor, config.rims, px)
    # objects lying flat, found by colour as the tabletop segmenter finds them
    valid = np.flatnonzero(np.isfinite(height.ravel()))
    flat = flat_objects(
        frame,
        raw.reshape(-1, 3)[valid],
        valid,
        height.ravel()[valid],
        surface.over_table.ravel()[valid],
        masks,
        config.table,
    )
    return ClutterSegmentation(surface.plane, masks + join_flat_bases(flat, masks, frame.color, px))
