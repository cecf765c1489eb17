"""Density clustering of point clouds, shared by the object clouds and the rod search."""

from __future__ import annotations

import numpy as np


def dbscan_labels(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (P,), -1 for noise, by open3d: fast and multithreaded. (scikit-learn's
    gives the same labels on a tree's rod candidates, but its input checks and parallel setup
    cost more than clustering a few hundred points: 3.5 ms against 0.2.)"""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    return np.asarray(
        pcd.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False), dtype=np.int64
    )
