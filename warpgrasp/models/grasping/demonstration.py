"""One-shot grasp demonstrations and their transfer to new instances (interaction warping,
METHOD.md §3).

A demonstration stores the object points the gripper held — the points of the fitted demo
object between the pads — both in the gripper frame and as indices of canonical model points.
On a new fitted instance the same canonical points are read off its warped cloud, and the rigid
transform that carries the gripper-frame points onto them (Kabsch) is the transferred grasp.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..arrays_file import read_arrays, write_arrays
from .gripper import Gripper
from .kabsch import kabsch

DEMO_FORMAT_VERSION = 1


class DemonstrationError(ValueError):
    """A demonstration file or request is malformed; the message says what is wrong."""


@dataclass
class Demonstration:
    name: str
    category: str
    gripper: str
    grasp_in_object: np.ndarray  # (4, 4) gripper pose in the demo object's frame at grasp time
    points_gripper: np.ndarray  # (K, 3) held points, gripper frame
    canonical_indices: np.ndarray  # (K,) int, indices of the matching canonical points
    width_m: float  # pad opening at the demonstration (object width between the pads)
    latent: np.ndarray  # (L,) demo object's fitted latent
    scale: np.ndarray  # (3,) demo object's fitted scale
    metadata: dict[str, Any] = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        meta = {
            **self.metadata,
            "name": self.name,
            "category": self.category,
            "gripper": self.gripper,
            "width_m": float(self.width_m),
            "format_version": DEMO_FORMAT_VERSION,
        }
        arrays = {
            "grasp_in_object": self.grasp_in_object,
            "points_gripper": self.points_gripper,
            "canonical_indices": self.canonical_indices.astype(np.int64),
            "latent": self.latent,
            "scale": self.scale,
        }
        return write_arrays(path, arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> Demonstration:
        path = Path(path)
        arrays, meta = read_arrays(
            path,
            "demonstration",
            ("grasp_in_object", "points_gripper", "canonical_indices", "latent", "scale"),
            ("name", "category", "gripper", "width_m"),
            DEMO_FORMAT_VERSION,
            DemonstrationError,
        )
        pts, idx = arrays["points_gripper"], arrays["canonical_indices"]
        if arrays["grasp_in_object"].shape != (4, 4):
            raise DemonstrationError(f"{path}: grasp_in_object must be 4x4")
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
            raise DemonstrationError(f"{path}: points_gripper must be (K>=3, 3), got {pts.shape}")
        if idx.shape != (len(pts),) or not np.issubdtype(idx.dtype, np.integer) or (idx < 0).any():
            raise DemonstrationError(
                f"{path}: canonical_indices must be {len(pts)} non-negative integers"
            )
        extra = {
            k: v
            for k, v in meta.items()
            if k not in ("name", "category", "gripper", "width_m", "format_version")
        }
        return cls(
            meta["name"],
            meta["category"],
            meta["gripper"],
            arrays["grasp_in_object"].astype(np.float64),
            pts.astype(np.float64),
            idx.astype(np.int64),
            float(meta["width_m"]),
            arrays["latent"].astype(np.float64),
            arrays["scale"].astype(np.float64),
            extra,
        )


def held_points(
    object_points: np.ndarray,
    grasp_pose: np.ndarray,
    gripper: Gripper,
    max_points: int = 256,
    margin: float = 0.004,
) -> np.ndarray:
    """Indices of object points (N, 3) between the open pads of a gripper at grasp_pose."""
    local = (object_points - grasp_pose[:3, 3]) @ grasp_pose[:3, :3]
    inside = (
        (np.abs(local[:, 0]) <= gripper.stroke_m / 2)
        & (np.abs(local[:, 1]) <= gripper.pad_width_m / 2 + margin)
        & (np.abs(local[:, 2]) <= gripper.pad_depth_m / 2 + margin)
    )
    idx = np.flatnonzero(inside)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    return idx


def make_demonstration(
    name: str,
    category: str,
    gripper: Gripper,
    grasp_pose: np.ndarray,
    completed: np.ndarray,
    object_pose: np.ndarray,
    latent: np.ndarray,
    scale: np.ndarray,
    min_points: int = 12,
) -> Demonstration:
    """Record a demonstration from a gripper pose and the fitted object it holds.

    grasp_pose: gripper -> frame; completed: the fitted object's canonical points (N, 3) in the
    same frame; object_pose: canonical object -> frame."""
    idx = held_points(completed, grasp_pose, gripper)
    if len(idx) < min_points:
        raise DemonstrationError(
            f"the gripper holds {len(idx)} points of the {category} (need {min_points}): "
            "is the gripper pose at the object?"
        )
    local = (completed[idx] - grasp_pose[:3, 3]) @ grasp_pose[:3, :3]
    width = float(local[:, 0].max() - local[:, 0].min())
    if width > gripper.stroke_m:
        raise DemonstrationError(
            f"the held part is {width * 1000:.0f} mm wide, more than the {gripper.name}'s "
            f"{gripper.stroke_m * 1000:.0f} mm stroke"
        )
    return Demonstration(
        name,
        category,
        gripper.name,
        np.linalg.inv(object_pose) @ grasp_pose,
        local,
        idx,
        width,
        np.asarray(latent, float),
        np.asarray(scale, float),
    )


@dataclass
class TransferredGrasp:
    pose: np.ndarray  # (4, 4) gripper -> frame
    width_m: float  # opening to command (object width + margin)
    residual_m: float  # RMS of the Kabsch fit: how rigidly the held points moved
    demonstration: str


def transfer(
    demo: Demonstration, completed: np.ndarray, gripper: Gripper, margin_m: float = 0.01
) -> TransferredGrasp | None:
    """The demonstration's grasp on a new fitted instance (its canonical points ``completed``
    (N, 3) in the frame of interest), or None when it does not fit the gripper."""
    if demo.canonical_indices.max() >= len(completed):
        raise DemonstrationError(
            f"demonstration {demo.name!r} indexes {demo.canonical_indices.max()} but the "
            f"model has {len(completed)} points: it was made with another model"
        )
    target = completed[demo.canonical_indices]
    pose = kabsch(demo.points_gripper, target)
    moved = demo.points_gripper @ pose[:3, :3].T + pose[:3, 3]
    residual = float(np.sqrt(np.mean(np.sum((moved - target) ** 2, axis=1))))
    local = (target - pose[:3, 3]) @ pose[:3, :3]
    width = float(local[:, 0].max() - local[:, 0].min()) + margin_m
    centre_x = float((local[:, 0].max() + local[:, 0].min()) / 2)
    pose[:3, 3] += pose[:3, 0] * centre_x  # centre the TCP between the new contacts
    if width - margin_m > gripper.stroke_m:
        return None
    return TransferredGrasp(pose, min(width, gripper.stroke_m), residual, demo.name)
