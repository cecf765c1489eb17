"""Rotation helpers: the 6-D Gram–Schmidt parametrisation, rotation sets for random starts."""

from __future__ import annotations

import itertools

import numpy as np
import torch


def gram_schmidt(r6: torch.Tensor) -> torch.Tensor:
    """(…, 2, 3) two row vectors -> (…, 3, 3) rotation with rows u', v', w' (METHOD.md §2)."""
    u, v = r6[..., 0, :], r6[..., 1, :]
    u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    v = v - (u * v).sum(-1, keepdim=True) * u
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack([u, v, torch.cross(u, v, dim=-1)], dim=-2)


def octahedral_group() -> np.ndarray:
    """The 24 proper rotations that map the coordinate axes onto themselves: (24, 3, 3)."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.stack(mats)


def axis_angle(axis: np.ndarray | list[float] | tuple[float, ...], angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` radians (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation R with R @ a ∥ b, for unit-able 3-vectors a, b (the shortest such rotation)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.eye(3)[np.argmin(np.abs(a))]
        return axis_angle(np.cross(a, perp), np.pi)
    return axis_angle(v, np.arctan2(np.linalg.norm(v), c))


def principal_frame(points: np.ndarray) -> np.ndarray:
    """Columns are the principal axes of a cloud (N, 3), as a proper rotation (3, 3)."""
    centred = points - points.mean(0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    vecs = vecs[:, ::-1].copy()
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] *= -1
    return vecs


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """n rotations uniform on SO(3) (from unit quaternions): (n, 3, 3)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=1,
    ).reshape(n, 3, 3)


def matrix_to_quaternion_xyzw(r: np.ndarray) -> np.ndarray:
    """A rotation matrix (3, 3) as a unit quaternion [x, y, z, w] with w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(r, dtype=np.float64)).as_quat()
    return q if q[3] >= 0 else -q
