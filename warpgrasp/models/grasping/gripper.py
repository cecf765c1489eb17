"""Parallel-jaw grippers as simple geometry in the grasp frame (README "Conventions"):
origin at the tool centre point midway between the finger pads, +z the approach direction,
+x the closing direction (finger 1 at -x, finger 2 at +x), y = z x x.

Each gripper is a palm box behind the fingers and two finger boxes whose inner faces are the
pads; the fingers' positions follow the opening width.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the grasp frame: centre (3,) and half extents (3,)."""

    centre: np.ndarray
    half: np.ndarray


@dataclass(frozen=True)
class Gripper:
    name: str
    stroke_m: float  # maximum opening between the pads
    pad_depth_m: float  # pad length along the approach (z), centred on the TCP
    pad_width_m: float  # pad size along y
    finger_thickness_m: float  # finger size along x, behind each pad
    finger_length_m: float  # from the palm face to the fingertip, along z
    palm_size_m: tuple[float, float, float]  # palm box extents (x, y, z)
    min_width_m: float = 0.0

    def __post_init__(self) -> None:
        for k in (
            "stroke_m",
            "pad_depth_m",
            "pad_width_m",
            "finger_thickness_m",
            "finger_length_m",
        ):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and 0 < v < 1):
                raise ValueError(f"gripper {self.name!r}: {k} must be in (0, 1) metres, got {v!r}")
        if len(self.palm_size_m) != 3 or not all(0 < float(v) < 1 for v in self.palm_size_m):
            raise ValueError(
                f"gripper {self.name!r}: palm_size_m must be three sizes in (0, 1) metres"
            )

    @property
    def fingertip_z(self) -> float:
        """z of the fingertips: the pads are centred on the TCP, so the tips are half a pad ahead."""
        return self.pad_depth_m / 2

    @property
    def palm_face_z(self) -> float:
        return self.fingertip_z - self.finger_length_m

    def boxes(self, width: float) -> dict[str, Box]:
        """Palm and fingers at an opening ``width`` (the pads' inner faces at x = ±width/2)."""
        w = float(np.clip(width, self.min_width_m, self.stroke_m))
        fz = self.fingertip_z - self.finger_length_m / 2
        fh = np.array([self.finger_thickness_m / 2, self.pad_width_m / 2, self.finger_length_m / 2])
        px, py, pz = self.palm_size_m
        return {
            "finger_left": Box(np.array([-(w / 2 + self.finger_thickness_m / 2), 0.0, fz]), fh),
            "finger_right": Box(np.array([w / 2 + self.finger_thickness_m / 2, 0.0, fz]), fh),
            "palm": Box(
                np.array([0.0, 0.0, self.palm_face_z - pz / 2]), np.array([px / 2, py / 2, pz / 2])
            ),
        }

    def closing_region(self, width: float) -> Box:
        """The space swept by the pads as they close from ``width``: what a grasp holds."""
        return Box(np.zeros(3), np.array([width / 2, self.pad_width_m / 2, self.pad_depth_m / 2]))

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["palm_size_m"] = list(self.palm_size_m)
        return d

    @classmethod
    def from_json(cls, data: dict[str, Any] | str | Path) -> Gripper:
        if isinstance(data, (str, Path)) and Path(data).is_file():
            data = json.loads(Path(data).read_text())
        elif isinstance(data, str):
            data = json.loads(data)
        assert isinstance(data, dict)
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"gripper description: unknown keys {unknown}; known: {sorted(known)}")
        try:
            return cls(**{**data, "palm_size_m": tuple(data["palm_size_m"])})
        except (KeyError, TypeError) as exc:
            raise ValueError(f"gripper description: {exc}") from None


# Approximate published dimensions (metres).
ROBOTIQ_2F85 = Gripper(
    "robotiq_2f85",
    stroke_m=0.085,
    pad_depth_m=0.035,
    pad_width_m=0.022,
    finger_thickness_m=0.012,
    finger_length_m=0.055,
    palm_size_m=(0.15, 0.06, 0.09),
)
FRANKA_HAND = Gripper(
    "franka_hand",
    stroke_m=0.08,
    pad_depth_m=0.018,
    pad_width_m=0.02,
    finger_thickness_m=0.01,
    finger_length_m=0.054,
    palm_size_m=(0.2, 0.06, 0.07),
)
GRIPPERS = {g.name: g for g in (ROBOTIQ_2F85, FRANKA_HAND)}


def load_gripper(spec: str | Path) -> Gripper:
    """A bundled gripper by name (``robotiq_2f85``, ``franka_hand``), or one described in a
    ``.json``, ``.yaml`` or ``.yml`` file with the fields of :class:`Gripper` (metres)."""
    if str(spec) in GRIPPERS:
        return GRIPPERS[str(spec)]
    path = Path(spec)
    if not path.is_file():
        raise ValueError(
            f"gripper {str(spec)!r}: neither a bundled gripper ({', '.join(GRIPPERS)}) "
            "nor a description file"
        )
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ValueError(f"gripper description {path}: not valid YAML ({exc})") from None
    elif path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"gripper description {path}: not valid JSON ({exc})") from None
    else:
        raise ValueError(f"gripper description {path}: use a .json, .yaml or .yml file")
    if not isinstance(data, dict):
        raise ValueError(f"gripper description {path}: expected a mapping of fields")
    return Gripper.from_json(data)


def grasp_frame(approach: np.ndarray, closing: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """A grasp pose (4, 4) from the approach (+z) and closing (+x) directions and the TCP;
    the closing direction is made orthogonal to the approach."""
    z = np.asarray(approach, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(closing, dtype=np.float64) - (np.asarray(closing) @ z) * z
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = tcp
    return pose


def points_in_box(points: np.ndarray, pose: np.ndarray, box: Box) -> np.ndarray:
    """Which points (P, 3) lie inside ``box`` of a gripper at ``pose`` (grasp -> cloud frame)."""
    local = (points - pose[:3, 3]) @ pose[:3, :3]  # into the grasp frame
    return np.all(np.abs(local - box.centre) <= box.half, axis=1)


def box_corners(pose: np.ndarray, box: Box) -> np.ndarray:
    """The 8 corners (8, 3) of a gripper box in the cloud frame."""
    signs = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
    )
    local = box.centre + signs * box.half
    return local @ pose[:3, :3].T + pose[:3, 3]
