"""From masked depth to clean per-object clouds: back-projection, flying-pixel removal, voxel
downsampling, DBSCAN (dominant cluster) and statistical outlier removal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..frames import CameraIntrinsics, RGBDFrame
from ..models.shape.free_space import FreeSpace


@dataclass(frozen=True)
class CloudConfig:
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0
    erode_px: int = 2  # mask erosion against flying pixels at object borders
    max_depth_jump: float = 0.03  # relative depth discontinuity that marks a flying pixel
    voxel_m: float | None = None  # None: about two pixels' footprint at the object's depth
    dbscan_eps_voxels: float = 2.5
    dbscan_min_points: int = 8
    outlier_neighbours: int = 16
    outlier_std: float = 2.5
    max_points: int = 4000
    min_object_points: int = 150  # fewer clean points than this is noise, not an object


def backproject(
    depth_m: np.ndarray, camera: CameraIntrinsics, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) in the camera's optical frame for valid pixels (under ``mask`` if given),
    and their flat pixel indices (P,). x = (u - cx) z / fx, y = (v - cy) z / fy."""
    valid = depth_m > 0
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    v, u = np.divmod(idx, depth_m.shape[1])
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


def dbscan_labels(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (P,), -1 for noise (open3d's implementation: fast, multithreaded)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    return np.asarray(
        pcd.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False), dtype=np.int64
    )


def remove_statistical_outliers(
    points: np.ndarray, neighbours: int, std_ratio: float
) -> np.ndarray:
    """Keep points whose mean distance to their k neighbours is within std_ratio sigmas."""
    if len(points) <= neighbours + 1:
        return np.ones(len(points), dtype=bool)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=neighbours + 1, workers=-1)
    mean = d[:, 1:].mean(1)
    return mean <= mean.mean() + std_ratio * mean.std()


def auto_voxel(points: np.ndarray, camera: CameraIntrinsics) -> float:
    """About two pixels' footprint at the cloud's median depth, at least 2 mm."""
    z = float(np.median(points[:, 2])) if len(points) else 1.0
    return max(0.002, 2.0 * z / camera.fx)


def clean_cloud(
    points: np.ndarray,
    camera: CameraIntrinsics,
    config: CloudConfig = CloudConfig(),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Indices of an object's raw points to keep: the dominant DBSCAN cluster minus
    statistical outliers, at most ``max_points`` of them drawn at random. (The outlier test
    runs on every point of the cluster: on a 4,000-point draw it was faster, but grasp success
    fell from 92% to 86% on the simulated scenes.)"""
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
    dominant = np.bincount(labels[labels >= 0]).argmax()
    keep = np.flatnonzero(labels[inverse] == dominant)
    inl = remove_statistical_outliers(points[keep], config.outlier_neighbours, config.outlier_std)
    keep = keep[inl]
    if len(keep) > config.max_points:
        rng = rng or np.random.default_rng(0)
        keep = keep[rng.choice(len(keep), config.max_points, replace=False)]
    return keep


def free_space(
    frame: RGBDFrame,
    mask: np.ndarray,
    points: np.ndarray,
    margin_px: int = 40,
    dilate_px: int = 3,
    occluder_m: float = 0.01,
) -> FreeSpace:
    """The :class:`FreeSpace` of an object seen under ``mask`` with clean ``points`` (P, 3).
    The mask is dilated by a few pixels (edge pixels lose depth); a pixel whose depth is more
    than ``occluder_m`` nearer than the object's near side (5th percentile) may hide it."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    # the crop may reach past the image: what the camera did not see is allowed
    y0, y1 = ys.min() - margin_px, ys.max() + 1 + margin_px
    x0, x1 = xs.min() - margin_px, xs.max() + 1 + margin_px
    iy0, iy1, ix0, ix1 = max(0, y0), min(h, y1), max(0, x0), min(w, x1)
    depth = frame.depth_m[iy0:iy1, ix0:ix1]
    near = float(np.percentile(points[:, 2], 5)) if len(points) else 0.0
    inside = ndimage.binary_dilation(mask[iy0:iy1, ix0:ix1], iterations=dilate_px)
    inside |= depth <= 0
    inside |= depth < near - occluder_m
    allowed = np.ones((y1 - y0, x1 - x0), dtype=bool)
    allowed[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0] = inside
    dist = ndimage.distance_transform_edt(~allowed).astype(np.float32)
    cam = frame.camera
    return FreeSpace(dist, int(x0), int(y0), cam.fx, cam.fy, cam.cx, cam.cy, w, h)


def hidden_share(
    frame: RGBDFrame, mask: np.ndarray, points: np.ndarray, occluder_m: float = 0.01
) -> float:
    """How much of an object's outline is not its own (0: in full view): the share of a ring
    3-6 px outside its mask that lies off the image or whose depth is more than ``occluder_m``
    nearer than the object's near side. There its silhouette is the image's edge or another
    object's, so its footprint is not the object's."""
    pad = 8
    ys, xs = np.nonzero(mask)
    y0, x0 = ys.min() - pad, xs.min() - pad  # may reach off the image
    crop = np.zeros((ys.max() + pad + 1 - y0, xs.max() + pad + 1 - x0), dtype=bool)
    crop[ys - y0, xs - x0] = True
    ring = ndimage.binary_dilation(crop, iterations=6) & ~ndimage.binary_dilation(
        crop, iterations=2
    )
    ry, rx = np.nonzero(ring)
    ry, rx = ry + y0, rx + x0
    h, w = mask.shape
    on = (ry >= 0) & (ry < h) & (rx >= 0) & (rx < w)
    depth = frame.depth_m[ry[on], rx[on]]
    near = float(np.percentile(points[:, 2], 5)) if len(points) else 0.0
    hidden = int((~on).sum()) + int(((depth > 0) & (depth < near - occluder_m)).sum())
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

    @property
    def num_points(self) -> int:
        return len(self.points)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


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
) -> ObjectCloud | None:
    """The clean cloud under ``mask`` (H, W) bool, or None when too little of it survives.
    ``usable``: :func:`usable_depth` of the frame, when the caller has it already."""
    if mask.shape != frame.depth.shape:
        raise ValueError(f"mask is {mask.shape}, frame is {frame.depth.shape}")
    if not mask.any():
        return None
    if usable is None:
        usable = usable_depth(frame, config)
    depth = frame.depth_m
    # erode within the mask's box (plus a margin): the same pixels as the whole image, cheaper
    ys, xs = np.nonzero(mask)
    pad = config.erode_px + 1
    y0, y1 = max(0, ys.min() - pad), min(mask.shape[0], ys.max() + 1 + pad)
    x0, x1 = max(0, xs.min() - pad), min(mask.shape[1], xs.max() + 1 + pad)
    d = depth[y0:y1, x0:x1]
    crop = mask[y0:y1, x0:x1] & (d >= config.min_depth_m) & (d <= config.max_depth_m)
    if config.erode_px > 0:
        crop = ndimage.binary_erosion(crop, iterations=config.erode_px, border_value=0)
    m = np.zeros_like(mask)
    m[y0:y1, x0:x1] = crop & usable[y0:y1, x0:x1]
    pts, _ = backproject(depth, frame.camera, m)
    pts = pts[clean_cloud(pts, frame.camera, config, rng)]
    if len(pts) < max(config.dbscan_min_points, config.min_object_points):
        return None
    return ObjectCloud(
        points=pts,
        mask=mask,
        box_xyxy=mask_box(mask),
        label=label,
        score=score,
        free_space=free_space(frame, mask, pts),
        hidden=hidden_share(frame, mask, pts),
    )
