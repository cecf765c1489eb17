"""Collision checks of a gripper pose against the support plane and scene points."""

from __future__ import annotations

import numpy as np

from .gripper import Gripper, box_corners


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
    return int(colliding_counts(pose[None], np.array([width]), gripper, points)[0])


def colliding_counts(
    poses: np.ndarray, widths: np.ndarray, gripper: Gripper, points: np.ndarray
) -> np.ndarray:
    """``colliding_points`` for many grasps at once: poses (C, 4, 4), widths (C,) -> (C,)."""
    counts = box_counts(poses, widths, gripper, points)
    return np.sum(list(counts.values()), axis=0) if counts else np.zeros(len(poses), dtype=int)


def box_counts(
    poses: np.ndarray, widths: np.ndarray, gripper: Gripper, points: np.ndarray
) -> dict[str, np.ndarray]:
    """Scene points inside each gripper box (palm, fingers) of many grasps: name -> (C,).
    All grasps in one batched pass over the points (float32): checking the candidates one by
    one was most of the grasp stage's time (measured 2x slower; a KD-tree per grasp, 1.6x)."""
    c = len(poses)
    open_boxes = gripper.boxes(gripper.stroke_m)
    names = list(open_boxes)
    empty = {n: np.zeros(c, dtype=int) for n in names}
    if c == 0 or len(points) == 0:
        return empty
    # no gripper box reaches further than this from its TCP (2F-85: 0.16 m)
    reach = max(float(np.linalg.norm(np.abs(b.centre) + b.half)) for b in open_boxes.values())
    tcp = poses[:, :3, 3]
    near = np.all((points > tcp.min(0) - reach) & (points < tcp.max(0) + reach), axis=1)
    pts = points[near].astype(np.float32)
    if len(pts) == 0:
        return empty
    rot = poses[:, :3, :3].astype(np.float32)
    # into each grasp frame: R^T (p - t) = p R - t R, one batched matmul
    local = pts @ rot - np.einsum("cj,cji->ci", tcp.astype(np.float32), rot)[:, None]  # (C, P, 3)
    axes = [np.ascontiguousarray(local[..., i]) for i in range(3)]  # 3 x (C, P)
    boxes = [gripper.boxes(float(w)) for w in widths]
    out = {}
    for name in names:
        lo = np.stack([b[name].centre - b[name].half for b in boxes]).astype(np.float32)
        hi = np.stack([b[name].centre + b[name].half for b in boxes]).astype(np.float32)
        inside = np.ones(local.shape[:2], dtype=bool)
        for i in range(3):  # per axis: numpy's .all over a length-3 axis is slow
            inside &= (axes[i] >= lo[:, i, None]) & (axes[i] <= hi[:, i, None])
        out[name] = inside.sum(1)
    return out
