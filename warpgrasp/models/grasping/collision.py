"""Collision checks of a gripper pose against the support plane and scene points."""

from __future__ import annotations

import numpy as np

from .gripper import Gripper, box_corners, points_in_box


def below_plane(
    pose: np.ndarray,
    gripper: Gripper,
    width: float,
    normal: np.ndarray,
    offset: float,
    tolerance: float = 0.003,
) -> bool:
    """Does any gripper box reach below the plane n·x + d = 0 (n up)?"""
    for box in gripper.boxes(width).values():
        if (box_corners(pose, box) @ normal + offset).min() < -tolerance:
            return True
    return False


def colliding_points(pose: np.ndarray, gripper: Gripper, width: float, points: np.ndarray) -> int:
    """How many scene points (P, 3) lie inside the palm or fingers."""
    if len(points) == 0:
        return 0
    near = np.linalg.norm(points - pose[:3, 3], axis=1) < 0.3  # cheap pre-filter
    pts = points[near]
    return int(sum(points_in_box(pts, pose, b).sum() for b in gripper.boxes(width).values()))
