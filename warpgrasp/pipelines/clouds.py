"""From masked depth to clean per-object clouds: back-projection, flying-pixel removal, voxel
downsampling, DBSCAN (the dominant cluster and the sizeable pieces beside it) and statistical
outlier removal."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from ..frames import CameraIntrinsics, RGBDFrame
from ..models.clustering import dbscan_labels
from ..models.shape.free_space import FreeSpace
from .image_boxes import box_of

if TYPE_CHECKING:
    from .tabletop import SupportPlane

# A pixel whose depth lies this close to the support plane shows the table, and the table hides
# nothing of what stands on it: its ray met nothing above the table before it (see on_table)
TABLE_M = 0.01
# An object with this many points within BASE_M of the support plane is seen resting on it (its
# fit's lowest point is held to the plane): the segmenters keep what is over 6 mm, a D435's
# noise at a metre is a few mm, and nothing standing on another object reaches this low
BASE_M = 0.02
BASE_POINTS = 10


@dataclass(frozen=True)
class CloudConfig:
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0
    erode_px: int = 2  # mask erosion against flying pixels at object borders
    max_depth_jump: float = 0.03  # relative depth discontinuity that marks a flying pixel
    voxel_m: float | None = None  # None: about two pixels' footprint at the object's depth
    dbscan_eps_voxels: float = 2.5
    dbscan_min_points: int = 8
    # clusters beside the dominant one kept with it: at least this share of its voxels, at most
    # this far from it (a mug's inside and its outer wall, parted by the rim's missing depth;
    # see joined_clusters). None: the dominant cluster alone.
    join_min_share: float | None = 0.03
    join_gap_m: float = 0.025
    # ... or at least this many voxels, whatever their share, within join_small_gap_m: a mug's
    # handle seen at 0.9 m is 19-50 voxels beside a 1,300-1,750-voxel body (1.4-3%), its roots
    # lost to the silhouette's flying pixels, its outer arc 2-27 mm from the body (see
    # joined_clusters). A big piece 26 mm away was a bowl's side resting on a mug.
    join_min_voxels: int = 15
    join_small_gap_m: float = 0.03
    outlier_neighbours: int = 16
    outlier_std: float = 2.5
    max_points: int = 4000
    min_object_points: int = 150  # fewer clean points than this is noise, not an object


def backproject(
    depth_m: np.ndarray,
    camera: CameraIntrinsics,
    mask: np.ndarray | None = None,
    offset: tuple[int, int] = (0, 0),
) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) in the camera's optical frame for valid pixels (under ``mask`` if given),
    and their flat pixel indices (P,) in ``depth_m``. x = (u - cx) z / fx, y = (v - cy) z / fy.
    ``offset``: the (row, column) of ``depth_m``'s first pixel when it is a crop of the image."""
    valid = depth_m > 0
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    v, u = np.divmod(idx, depth_m.shape[1])
    v, u = v + offset[0], u + offset[1]
    z = depth_m.ravel()[idx].astype(np.float64)
    pts = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=1)
    return pts, idx


def flying_pixels(depth_m: np.ndarray, max_jump: float) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour by more than max_jump x depth (H, W) bool:
    the mixed readings a depth camera returns along object silhouettes."""
    d = depth_m
    jump = np.zeros_like(d, dtype=bool)
    for axis in (0, 1):
        diff = np.abs(np.diff(d, axis=axis))
        both = (np.take(d, range(1, d.shape[axis]), axis=axis) > 0) & (
            np.take(d, range(d.shape[axis] - 1), axis=axis) > 0
        )
        big = (
            diff > max_jump * np.maximum(np.take(d, range(1, d.shape[axis]), axis=axis), 1e-6)
        ) & both
        if axis == 0:
            jump[1:] |= big
            jump[:-1] |= big
        else:
            jump[:, 1:] |= big
            jump[:, :-1] |= big
    return jump


def voxel_downsample(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per occupied voxel (V, 3), and each point's voxel index (P,)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    # one int64 per voxel: 1-D unique is ~10x faster than np.unique(axis=0) on rows
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    # per-axis bincount sums: several times faster than np.add.at
    sums = np.stack([np.bincount(inverse, points[:, k], len(counts)) for k in range(3)], 1)
    return sums / counts[:, None], inverse


def remove_statistical_outliers(
    points: np.ndarray, neighbours: int, std_ratio: float, among: np.ndarray | None = None
) -> np.ndarray:
    """Keep points whose mean distance to their k neighbours is within std_ratio sigmas.
    ``among``: the cloud the neighbours come from, when ``points`` are a draw from it (the
    draw's own neighbours would be sparser than the cloud's); default ``points`` themselves."""
    reference = points if among is None else among
    if len(reference) <= neighbours + 1:
        return np.ones(len(points), dtype=bool)
    from scipy.spatial import cKDTree

    # each point is in the reference: its first neighbour is itself, at 0
    d, _ = cKDTree(reference).query(points, k=neighbours + 1, workers=-1)
    mean = d[:, 1:].mean(1)
    return mean <= mean.mean() + std_ratio * mean.std()


def joined_clusters(centres: np.ndarray, labels: np.ndarray, config: CloudConfig) -> np.ndarray:
    """Which voxels (V,) to keep: the dominant DBSCAN cluster's, and those of any other cluster
    of at least ``join_min_share`` of its size within ``join_gap_m`` of it: parts of the object
    that missing depth parted from it. The mask's erosion also eats into the pixels around
    missing depth, and a mug's rim seen from above has none: on rendered mug-on-tree frames
    (SYNTHETIC) DBSCAN split the mug into its inside and its outer wall with the handle
    (598 / 644, 1095 / 945, 1140 / 910 voxels, 12-22 mm apart) or cut the handle off (140
    voxels, 6 mm), and the dominant piece alone gave the fit no handle: yaw errors of 90-150
    degrees with the handle in view. On the annotated real frames two objects gain a piece
    (737 voxels beside 1,310, 454 beside 3,161) and no name changes; the pieces left out
    there are specks (under 3%) or 4-10 cm away.

    A piece under the share joins too when it holds at least ``join_min_voxels`` and lies
    within ``join_small_gap_m``: on the 30 rendered mug-on-tree frames of bench/placement.py
    a handle in full view was such a piece (19-50 voxels, 1.4-3% of the body, up to 27 mm
    away); given no handle, the fits of two of them were turned 36 and 55 degrees off. Specks
    (DBSCAN's 8 to 14 voxels) stay out, and so does a small piece that lies within the
    dominant piece's outline in the image: what an opening shows of a container's floor past
    a stereo shadow (a rendered household mug's, 96 voxels, took its fit from 3.1 to 4.5 mm
    and its name to unknown). On the annotated real frames no name changes."""
    from scipy.spatial import cKDTree

    sizes = np.bincount(labels[labels >= 0])
    dominant = int(sizes.argmax())
    keep = labels == dominant
    if config.join_min_share is None:
        return keep
    share = sizes >= config.join_min_share * sizes[dominant]
    big = np.flatnonzero(share | (sizes >= config.join_min_voxels))
    others = [k for k in big if k != dominant]
    if not others:
        return keep
    body = centres[keep]
    tree = cKDTree(body)
    for k in others:
        mine = labels == k
        reach = config.join_gap_m if share[k] else config.join_small_gap_m
        gap = tree.query(centres[mine], distance_upper_bound=reach)[0].min()
        if gap > reach:
            continue
        if not share[k] and _mostly_within_outline(centres[mine], body):
            continue  # a small piece seen through an opening of the body
        keep |= mine
    return keep


def _mostly_within_outline(piece: np.ndarray, body: np.ndarray) -> bool:
    """Do most of ``piece``'s points (P, 3) lie within ``body``'s (B, 3) outline in the image
    (the hull of their rays x/z, y/z)? A body seen edge-on, a line, encloses nothing."""
    from scipy.spatial import Delaunay, QhullError

    try:
        hull = Delaunay(body[:, :2] / body[:, 2:])
    except QhullError:
        return False
    return bool((hull.find_simplex(piece[:, :2] / piece[:, 2:]) >= 0).mean() > 0.5)


def auto_voxel(points: np.ndarray, camera: CameraIntrinsics) -> float:
    """About two pixels' footprint at the cloud's median depth, at least 2 mm."""
    z = float(np.median(points[:, 2])) if len(points) else 1.0
    return max(0.002, 2.0 * z / camera.fx)


# the outlier test takes 1-5% of a real object's points (median 2.5%: 36 objects, 4 real frames)
DRAW_SPARE = 1.1


def clean_cloud(
    points: np.ndarray,
    camera: CameraIntrinsics,
    config: CloudConfig = CloudConfig(),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Indices of an object's raw points to keep: the dominant DBSCAN cluster (with the pieces
    beside it, ``joined_clusters``) minus statistical outliers, at most ``max_points`` of them drawn at random. Each point is
    tested against its neighbours in the whole cluster, drawn or not: testing a 4,000-point
    draw against itself (a sparser cloud) cut grasp success in simulation from 92% to 86%."""
    none = np.zeros(0, dtype=np.int64)
    if len(points) < config.dbscan_min_points:
        return none
    voxel = config.voxel_m or auto_voxel(points, camera)
    centres, inverse = voxel_downsample(points, voxel)
    labels = dbscan_labels(
        centres, config.dbscan_eps_voxels * voxel, min(config.dbscan_min_points, len(centres))
    )
    if (labels < 0).all():
        return none
    keep = np.flatnonzero(joined_clusters(centres, labels, config)[inverse])
    if len(keep) <= config.max_points:
        inl = remove_statistical_outliers(
            points[keep], config.outlier_neighbours, config.outlier_std
        )
        return keep[inl]
    # a big object: only a draw of it is kept, so only the draw is tested, each point against
    # its neighbours in the whole cluster (the same test, a fraction of the queries). A little
    # more than max_points is drawn, as the test takes some away.
    rng = rng or np.random.default_rng(0)
    n = min(len(keep), int(np.ceil(config.max_points * DRAW_SPARE)))
    draw = keep[rng.choice(len(keep), n, replace=False)]
    inl = remove_statistical_outliers(
        points[draw], config.outlier_neighbours, config.outlier_std, among=points[keep]
    )
    return draw[inl][: config.max_points]


def on_table(
    frame: RGBDFrame, plane: SupportPlane, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """Which pixels (``rows``, ``cols``, their ``depth`` in metres; any equal shapes) show the
    support plane itself: depth within ``TABLE_M`` of it. Such a pixel is no occluder, however
    much nearer than an object it is: the table in front of an object lying on it is nearer
    than the object's near side, yet the camera saw past everything above the table there."""
    cam = frame.camera
    x = (cols - cam.cx) * depth / cam.fx
    y = (rows - cam.cy) * depth / cam.fy
    height = plane.height(np.stack([x, y, depth], axis=-1))
    return (depth > 0) & (np.abs(height) <= TABLE_M)


def free_space(
    frame: RGBDFrame,
    mask: np.ndarray,
    points: np.ndarray,
    margin_px: int = 40,
    dilate_px: int = 3,
    occluder_m: float = 0.01,
    plane: SupportPlane | None = None,
) -> FreeSpace:
    """The :class:`FreeSpace` of an object seen under ``mask`` with clean ``points`` (P, 3).
    The mask is dilated by a few pixels (edge pixels lose depth); a pixel whose depth is more
    than ``occluder_m`` nearer than the object's near side (5th percentile) may hide it, unless
    it shows the support ``plane`` (``on_table``).

    Why the plane: the table in front of an object is nearer than the object's near side, and
    was taken for an occluder, behind which a fit could spread unchecked: a marker lying on
    tabletop_06 (REAL) was named a plate, the plate's disc over the table in front of it;
    with the table no occluder, it is unknown (measured with this alone, and with
    ``hidden_share``'s alone)."""
    h, w = mask.shape
    rows, cols = box_of(mask)
    # the crop may reach past the image: what the camera did not see is allowed
    y0, y1 = rows.start - margin_px, rows.stop + margin_px
    x0, x1 = cols.start - margin_px, cols.stop + margin_px
    iy0, iy1, ix0, ix1 = max(0, y0), min(h, y1), max(0, x0), min(w, x1)
    depth = frame.depth_m[iy0:iy1, ix0:ix1]
    near = float(np.percentile(points[:, 2], 5)) if len(points) else 0.0
    inside = ndimage.binary_dilation(mask[iy0:iy1, ix0:ix1], iterations=dilate_px)
    inside |= depth <= 0
    nearer = depth < near - occluder_m
    if plane is not None:
        rows_, cols_ = np.mgrid[iy0:iy1, ix0:ix1]
        nearer &= ~on_table(frame, plane, rows_, cols_, depth)
    inside |= nearer
    allowed = np.ones((y1 - y0, x1 - x0), dtype=bool)
    allowed[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0] = inside
    dist = ndimage.distance_transform_edt(~allowed).astype(np.float32)
    cam = frame.camera
    return FreeSpace(dist, int(x0), int(y0), cam.fx, cam.fy, cam.cx, cam.cy, w, h)


def hidden_share(
    frame: RGBDFrame,
    mask: np.ndarray,
    points: np.ndarray,
    occluder_m: float = 0.01,
    plane: SupportPlane | None = None,
) -> float:
    """How much of an object's outline is not its own (0: in full view): the share of a ring
    3-6 px outside its mask that lies off the image or whose depth is more than ``occluder_m``
    nearer than the object's near side, and is not the support ``plane`` (``on_table``). There
    its silhouette is the image's edge or another object's, so its footprint is not the
    object's. (Without the plane, the table in front of the markers lying on tabletop_06 and
    _07, REAL, made 11% and 25% of their outlines "hidden" (0% with it), so that their
    elongated footprints were not judged.)"""
    pad = 8
    rows, cols = box_of(mask)
    y0, x0 = rows.start - pad, cols.start - pad  # may reach off the image
    crop = np.pad(mask[rows, cols], pad)
    ring = ndimage.binary_dilation(crop, iterations=6) & ~ndimage.binary_dilation(
        crop, iterations=2
    )
    ry, rx = np.nonzero(ring)
    ry, rx = ry + y0, rx + x0
    h, w = mask.shape
    on = (ry >= 0) & (ry < h) & (rx >= 0) & (rx < w)
    depth = frame.depth_m[ry[on], rx[on]]
    near = float(np.percentile(points[:, 2], 5)) if len(points) else 0.0
    nearer = (depth > 0) & (depth < near - occluder_m)
    if plane is not None:
        nearer &= ~on_table(frame, plane, ry[on], rx[on], depth)
    hidden = int((~on).sum()) + int(nearer.sum())
    return hidden / max(1, len(ry))


@dataclass
class ObjectCloud:
    """One object's observation: its clean cloud (camera frame), 2-D mask and box, and where
    the frame shows its surface cannot be (None when the cloud came without a frame)."""

    points: np.ndarray  # (P, 3) metres, camera frame
    mask: np.ndarray  # (H, W) bool
    box_xyxy: tuple[float, float, float, float]
    label: str = "unknown"
    score: float = 1.0
    free_space: FreeSpace | None = None
    hidden: float = 0.0  # share of its outline that something nearer borders (hidden_share)
    rests_on: SupportPlane | None = None  # the plane its base is seen on (see resting_on)

    @property
    def num_points(self) -> int:
        return len(self.points)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of the pixels of ``mask`` (not empty), x1 and y1 past the last one."""
    rows, cols = box_of(mask)
    return float(cols.start), float(rows.start), float(cols.stop), float(rows.stop)


def usable_depth(frame: RGBDFrame, config: CloudConfig = CloudConfig()) -> np.ndarray:
    """Pixels whose depth can become object points (H, W) bool: in range and not flying.
    A property of the frame, so computed once for all its masks."""
    depth = frame.depth_m
    in_range = (depth >= config.min_depth_m) & (depth <= config.max_depth_m)
    return in_range & ~flying_pixels(depth, config.max_depth_jump)


def mask_to_cloud(
    frame: RGBDFrame,
    mask: np.ndarray,
    config: CloudConfig = CloudConfig(),
    rng: np.random.Generator | None = None,
    label: str = "unknown",
    score: float = 1.0,
    usable: np.ndarray | None = None,
    plane: SupportPlane | None = None,
) -> ObjectCloud | None:
    """The clean cloud under ``mask`` (H, W) bool, or None when too little of it survives.
    ``usable``: :func:`usable_depth` of the frame, when the caller has it already; ``plane``:
    the support plane, where known (what its free space and hidden share may not count as
    an occluder)."""
    if mask.shape != frame.depth.shape:
        raise ValueError(f"mask is {mask.shape}, frame is {frame.depth.shape}")
    if not mask.any():
        return None
    if usable is None:
        usable = usable_depth(frame, config)
    # all in the mask's box (plus the erosion's margin): the same pixels as the whole image
    box = box_of(mask, config.erode_px + 1)
    d = frame.depth_m[box]
    crop = mask[box] & (d >= config.min_depth_m) & (d <= config.max_depth_m)
    if config.erode_px > 0:
        crop = ndimage.binary_erosion(crop, iterations=config.erode_px, border_value=0)
    pts, _ = backproject(d, frame.camera, crop & usable[box], (box[0].start, box[1].start))
    pts = pts[clean_cloud(pts, frame.camera, config, rng)]
    if len(pts) < max(config.dbscan_min_points, config.min_object_points):
        return None
    return ObjectCloud(
        points=pts,
        mask=mask,
        box_xyxy=mask_box(mask),
        label=label,
        score=score,
        free_space=free_space(frame, mask, pts, plane=plane),
        hidden=hidden_share(frame, mask, pts, plane=plane),
        rests_on=plane if plane is not None and resting_on(pts, plane) else None,
    )


def resting_on(points: np.ndarray, plane: SupportPlane) -> bool:
    """Is the object of ``points`` (P, 3) seen resting on ``plane``: some of its points (its
    base) within ``BASE_M`` of it? Not one standing on another object, nor one whose base is
    hidden (behind another, below the image's edge): what is not seen is not assumed."""
    return int((plane.height(points) <= BASE_M).sum()) >= BASE_POINTS
