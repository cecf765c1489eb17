"""Rotation helpers: the 6-D Gram–Schmidt parametrisation, rotation sets for random starts."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from scipy.spatial.transform import Rotation


def gram_schmidt(r6: torch.Tensor) -> torch.Tensor:
    """(…, 2, 3) two row vectors -> (…, 3, 3) rotation with rows u', v', w' (METHOD.md §2)."""
    u, v = r6[..., 0, :], r6[..., 1, :]
    u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    v = v - (u * v).sum(-1, keepdim=True) * u
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.stack([u, v, torch.cross(u, v, dim=-1)], dim=-2)


def octahedral_group() -> np.ndarray:
    """The 24 proper rotations that map the coordinate axes onto themselves: (24, 3, 3). Built
    here rather than by scipy's ``Rotation.create_group("O")``: the so3 fit starts from them in
    this order, and scipy's order differs."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.stack(mats)


def axis_angle(axis: np.ndarray | list[float] | tuple[float, ...], angle: float) -> np.ndarray:
    """Rotation matrix about ``axis`` (normalised here) by ``angle`` radians: (3, 3)."""
    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation R with R @ a ∥ b, for non-zero 3-vectors a, b: (3, 3). Opposite
    vectors turn by 180° about the axis perpendicular to ``a`` nearest its smallest component."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    if np.linalg.norm(np.cross(a, b)) < 1e-9 and a @ b < 0:  # scipy's choice of axis differs
        perp = np.eye(3)[np.argmin(np.abs(a))]
        return axis_angle(np.cross(a, perp), np.pi)
    return Rotation.align_vectors(b[None], a[None])[0].as_matrix()


def principal_frame(points: np.ndarray) -> np.ndarray:
    """Columns are the principal axes of a cloud (N, 3), as a proper rotation (3, 3)."""
    centred = points - points.mean(0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    vecs = vecs[:, ::-1].copy()
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] *= -1
    return vecs


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """n rotations uniform on SO(3), from normally drawn quaternions [x, y, z, w]: (n, 3, 3).
    The draw order is part of the contract: fits seeded alike start alike."""
    return Rotation.from_quat(rng.normal(size=(n, 4))).as_matrix().reshape(n, 3, 3)


def matrix_to_quaternion_xyzw(r: np.ndarray) -> np.ndarray:
    """A rotation matrix (3, 3) as a unit quaternion [x, y, z, w] with w >= 0."""
    q = Rotation.from_matrix(np.asarray(r, dtype=np.float64)).as_quat()
    return q if q[3] >= 0 else -q
