"""The bundled grasp demonstrations: for each category, gripper poses on the canonical shape
(latent 0, scale 1), recorded by closing the gripper model on it (``make_demonstration``).

Axis-symmetric categories get copies rotated about their axis, so that transferred grasps
include reachable variants whatever the object's yaw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..grasping.demonstration import Demonstration, DemonstrationError, make_demonstration
from ..grasping.gripper import ROBOTIQ_2F85, Gripper, grasp_frame
from ..shape.model import ShapeModel
from ..shape.rotations import axis_angle

DEMO_DIR = Path(__file__).resolve().parent / "demos"
SYMMETRIC = {"cup", "bowl", "plate", "bottle", "can"}
YAW_COPIES = 8


def demo_poses(category: str, points: np.ndarray) -> dict[str, np.ndarray]:
    """Named grasp poses in the canonical frame for a category, from its canonical points."""
    lo, hi = points.min(0), points.max(0)
    top, bottom = hi[2], lo[2]
    height = top - bottom
    radial = np.linalg.norm(points[:, :2], axis=1)
    near_top = points[:, 2] > top - 0.1 * height
    down = np.array([0.0, 0.0, -1.0])
    poses: dict[str, np.ndarray] = {}
    if category in ("mug", "bowl", "cup"):
        # by the rim, on the side away from a handle (-x), fingers across the wall
        ring = near_top & (points[:, 0] < 0)
        r_rim = float(np.percentile(radial[ring], 60)) if ring.any() else float(-lo[0])
        poses["rim"] = grasp_frame(
            down, np.array([1.0, 0.0, 0.0]), np.array([-r_rim, 0.0, top - 0.012])
        )
    if category == "mug":
        body_r = float(np.percentile(radial[points[:, 0] < 0], 90))
        handle = points[points[:, 0] > body_r + 0.006]
        if len(handle) > 20:
            z_mid = float(np.median(handle[:, 2]))
            x_out = float(np.percentile(handle[:, 0], 90))
            poses["handle"] = grasp_frame(
                np.array([-1.0, 0.0, 0.0]),
                np.array([0.0, 1.0, 0.0]),
                np.array([x_out - 0.008, 0.0, z_mid]),
            )
    if category in ("cup", "bottle", "can"):
        z = bottom + (0.55 if category != "bottle" else 0.35) * height
        poses["side"] = grasp_frame(
            np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, z])
        )
    if category == "plate":
        ring = points[:, 2] > top - 0.3 * height
        r_rim = float(np.percentile(radial[ring], 90))
        approach = np.array([0.5, 0.0, -0.866])  # tilted 30° outwards: fingers clear the table
        poses["rim"] = grasp_frame(
            approach, np.array([1.0, 0.0, 0.0]), np.array([-r_rim + 0.008, 0.0, top - 0.006])
        )
    if category == "open_box":
        # by a long wall, fingers across it, from above
        wall_y = float(hi[1])
        poses["wall"] = grasp_frame(
            down, np.array([0.0, 1.0, 0.0]), np.array([0.0, wall_y - 0.004, top - 0.012])
        )
    if category == "mug_tree":
        # round the post from the side, low (a third up: above the base, below the branches)
        poses["post"] = grasp_frame(
            np.array([1.0, 0.0, 0.0]),
            np.array([0.0, 1.0, 0.0]),
            np.array([0.0, 0.0, bottom + 0.3 * height]),
        )
    if category == "box":
        short = int(np.argmin((hi - lo)[:2]))
        closing = np.eye(3)[short]
        poses["top_across_short_side"] = grasp_frame(
            down, closing, np.array([0.0, 0.0, top - 0.015])
        )
        long_ax = 1 - short
        poses["side_across_short_side"] = grasp_frame(
            -np.eye(3)[long_ax],
            closing,
            np.array([0.0, 0.0, 0.0]) + np.eye(3)[long_ax] * (hi[long_ax] - 0.015),
        )
    return poses


def build_bundled(model: ShapeModel, gripper: Gripper = ROBOTIQ_2F85) -> list[Demonstration]:
    """Every bundled demonstration of one category model."""
    points = model.instance_points()
    identity = np.eye(4)
    demos = []
    for name, pose in demo_poses(model.category, points).items():
        yaws = range(YAW_COPIES) if model.category in SYMMETRIC else range(1)
        for k in yaws:
            rot = np.eye(4)
            rot[:3, :3] = axis_angle([0, 0, 1], 2 * np.pi * k / YAW_COPIES)
            label = f"{model.category}.{name}" + (
                f"@{360 * k // YAW_COPIES}" if model.category in SYMMETRIC else ""
            )
            try:
                demo = make_demonstration(
                    label,
                    model.category,
                    gripper,
                    rot @ pose,
                    points,
                    identity,
                    np.zeros(model.num_components),
                    np.ones(3),
                )
            except DemonstrationError:
                continue  # e.g. a wide variant that the stroke cannot take
            demo.metadata["source"] = "bundled"
            demos.append(demo)
    return demos


def load_bundled(category: str) -> list[Demonstration]:
    """The bundled demonstration files of a category (written by ``make zoo``)."""
    return [Demonstration.load(p) for p in sorted(DEMO_DIR.glob(f"{category}.*.npz"))]
