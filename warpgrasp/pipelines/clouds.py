"""From masked depth to clean per-object clouds: back-projection, flying-pixel removal, voxel
downsampling, DBSCAN (dominant cluster) and statistical outlier removal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..frames import CameraIntrinsics, RGBDFrame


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
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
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

    d, _ = cKDTree(points).query(points, k=neighbours + 1)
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
    """Boolean keep-mask (P,) for an object's raw points: the dominant DBSCAN cluster, minus
    statistical outliers."""
    keep = np.zeros(len(points), dtype=bool)
    if len(points) < config.dbscan_min_points:
        return keep
    voxel = config.voxel_m or auto_voxel(points, camera)
    centres, inverse = voxel_downsample(points, voxel)
    labels = dbscan_labels(
        centres, config.dbscan_eps_voxels * voxel, min(config.dbscan_min_points, len(centres))
    )
    if (labels < 0).all():
        return keep
    dominant = np.bincount(labels[labels >= 0]).argmax()
    keep = labels[inverse] == dominant
    inl = remove_statistical_outliers(points[keep], config.outlier_neighbours, config.outlier_std)
    keep[np.flatnonzero(keep)[~inl]] = False
    return keep


@dataclass
class ObjectCloud:
    """One object's observation: its clean cloud (camera frame), 2-D mask and box."""

    points: np.ndarray  # (P, 3) metres, camera frame
    mask: np.ndarray  # (H, W) bool
    box_xyxy: tuple[float, float, float, float]
    label: str = "unknown"
    score: float = 1.0

    @property
    def num_points(self) -> int:
        return len(self.points)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def mask_to_cloud(
    frame: RGBDFrame,
    mask: np.ndarray,
    config: CloudConfig = CloudConfig(),
    rng: np.random.Generator | None = None,
    label: str = "unknown",
    score: float = 1.0,
) -> ObjectCloud | None:
    """The clean cloud under ``mask`` (H, W) bool, or None when too little of it survives."""
    if mask.shape != frame.depth.shape:
        raise ValueError(f"mask is {mask.shape}, frame is {frame.depth.shape}")
    depth = frame.depth_m
    in_range = (depth >= config.min_depth_m) & (depth <= config.max_depth_m)
    m = mask & in_range
    if config.erode_px > 0:
        m = ndimage.binary_erosion(m, iterations=config.erode_px, border_value=0)
    m &= ~flying_pixels(depth, config.max_depth_jump)
    pts, _ = backproject(depth, frame.camera, m)
    keep = clean_cloud(pts, frame.camera, config, rng)
    pts = pts[keep]
    if len(pts) < max(config.dbscan_min_points, config.min_object_points):
        return None
    if len(pts) > config.max_points:
        rng = rng or np.random.default_rng(0)
        pts = pts[rng.choice(len(pts), config.max_points, replace=False)]
    return ObjectCloud(points=pts, mask=mask, box_xyxy=mask_box(mask), label=label, score=score)
