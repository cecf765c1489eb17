"""One placement demonstration and its transfer to new instances (METHOD.md §3b).

Recorded from both objects fitted at the demonstrated placement: where the child comes within
3 cm of the parent, each kept parent point is stored as the index of its canonical parent point
and as a "virtual point" riding on the child (its 10 nearest canonical child points and the
offsets from them, in the child's frame). On new fitted instances the virtual points are rebuilt
on the warped child and one Kabsch fit carries them onto the warped parent's points at the
stored indices: that is the child's target pose.

As in the original, the offsets are metric: scaling them with the new child measured no better
on resized bowls on a mug (left 3.8 and 5.6 mm above resting at 0.8x and 1.3x, against 7.3 and
0.8 mm); an overlap they leave is for the refinement (``predict.py``). Unlike the original, the
file is plain arrays and JSON (no pickle) and the prediction carries its own residual.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..arrays_file import read_arrays, write_arrays
from ..grasping.kabsch import kabsch
from .rods import Rod

PLACE_FORMAT_VERSION = 1
CONTACT_M = 0.03  # child-parent pairs closer than this define the placement
MAX_PAIRS = 100
NEIGHBOURS = 10
# a demonstration whose child stands this close to the parent's vertical axis put it on the
# axis (a bowl centred on a mug, a bottle in the middle of a box): see transfer_placement
COAXIAL_M = 0.005


class PlaceDemonstrationError(ValueError):
    """A placement demonstration file or request is malformed; the message says what."""


@dataclass
class PlaceDemonstration:
    name: str
    child: str  # child category (the object moved)
    parent: str  # parent category (what it is placed on or in)
    child_neighbours: np.ndarray  # (P, K) int: canonical child points each virtual point rides on
    child_offsets: np.ndarray  # (P, K, 3): from them to the parent point, child frame, metres
    parent_indices: np.ndarray  # (P,) int: canonical parent points the virtual points must meet
    child_in_parent: np.ndarray  # (4, 4) the demonstrated child pose in the parent's frame
    pre_place_m: np.ndarray  # (3,) where the last motion starts, from the target, parent frame
    child_latent: np.ndarray = field(default_factory=lambda: np.zeros(0))
    child_scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    parent_latent: np.ndarray = field(default_factory=lambda: np.zeros(0))
    parent_scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    metadata: dict[str, Any] = field(default_factory=dict)
    # (P, 3) the parent points at ``parent_indices`` as demonstrated, in the parent's frame
    parent_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # (2, 3) root and direction, parent frame, of the rod the child hangs on (a tree's branch;
    # models/placing/rods.py); (0, 3) where the contact is not on a rod
    parent_rod: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def rod(self) -> Rod | None:
        if self.parent_rod.shape != (2, 3) or len(self.parent_points) != self.num_points:
            return None
        return Rod(self.parent_rod[0], self.parent_rod[1], 0.0)

    @property
    def num_points(self) -> int:
        return len(self.parent_indices)

    def save(self, path: str | Path) -> Path:
        meta = {
            **self.metadata,
            "name": self.name,
            "child": self.child,
            "parent": self.parent,
            "format_version": PLACE_FORMAT_VERSION,
        }
        arrays = {
            "child_neighbours": self.child_neighbours.astype(np.int64),
            "child_offsets": self.child_offsets.astype(np.float64),
            "parent_indices": self.parent_indices.astype(np.int64),
            "child_in_parent": self.child_in_parent.astype(np.float64),
            "pre_place_m": self.pre_place_m.astype(np.float64),
            "child_latent": self.child_latent.astype(np.float64),
            "child_scale": self.child_scale.astype(np.float64),
            "parent_latent": self.parent_latent.astype(np.float64),
            "parent_scale": self.parent_scale.astype(np.float64),
            "parent_points": self.parent_points.astype(np.float64),
            "parent_rod": self.parent_rod.astype(np.float64),
        }
        return write_arrays(path, arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> PlaceDemonstration:
        path = Path(path)
        arrays, meta = read_arrays(
            path,
            "placement demonstration",
            (
                "child_neighbours",
                "child_offsets",
                "parent_indices",
                "child_in_parent",
                "pre_place_m",
            ),
            ("name", "child", "parent"),
            PLACE_FORMAT_VERSION,
            PlaceDemonstrationError,
        )
        nb, off, idx = arrays["child_neighbours"], arrays["child_offsets"], arrays["parent_indices"]
        p = len(idx)
        if p < 3 or idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or (idx < 0).any():
            raise PlaceDemonstrationError(
                f"{path}: parent_indices must be >= 3 non-negative integers"
            )
        if (
            nb.ndim != 2
            or nb.shape[0] != p
            or not np.issubdtype(nb.dtype, np.integer)
            or (nb < 0).any()
        ):
            raise PlaceDemonstrationError(
                f"{path}: child_neighbours must be ({p}, K) non-negative integers"
            )
        if off.shape != (*nb.shape, 3):
            raise PlaceDemonstrationError(
                f"{path}: child_offsets must be {(*nb.shape, 3)}, got {off.shape}"
            )
        if arrays["child_in_parent"].shape != (4, 4) or arrays["pre_place_m"].shape != (3,):
            raise PlaceDemonstrationError(
                f"{path}: child_in_parent must be 4x4 and pre_place_m a 3-vector"
            )
        extra = {
            k: v for k, v in meta.items() if k not in ("name", "child", "parent", "format_version")
        }
        get = lambda k, default: arrays[k].astype(np.float64) if k in arrays else default  # noqa: E731
        points, rod = get("parent_points", np.zeros((0, 3))), get("parent_rod", np.zeros((0, 3)))
        if len(points) and points.shape != (p, 3):
            raise PlaceDemonstrationError(
                f"{path}: parent_points must be ({p}, 3), got {points.shape}"
            )
        if len(rod) and (
            rod.shape != (2, 3) or not np.isfinite(rod).all() or np.linalg.norm(rod[1]) < 0.5
        ):
            raise PlaceDemonstrationError(
                f"{path}: parent_rod must be (2, 3): a root and a unit direction, got {rod.shape}"
            )
        return cls(
            meta["name"],
            meta["child"],
            meta["parent"],
            nb.astype(np.int64),
            off.astype(np.float64),
            idx.astype(np.int64),
            arrays["child_in_parent"].astype(np.float64),
            arrays["pre_place_m"].astype(np.float64),
            get("child_latent", np.zeros(0)),
            get("child_scale", np.ones(3)),
            get("parent_latent", np.zeros(0)),
            get("parent_scale", np.ones(3)),
            extra,
            points,
            rod,
        )


def _local(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N, 3) from the frame of interest into an object's frame (pose: object -> frame)."""
    return (points - pose[:3, 3]) @ pose[:3, :3]


def _farthest_point_order(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` points (N, 3) spread by farthest-point sampling (from the first)."""
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(min(count, len(points)) - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen)


def record_placement(
    name: str,
    child: str,
    parent: str,
    child_completed: np.ndarray,
    child_pose: np.ndarray,
    child_scale: np.ndarray,
    parent_completed: np.ndarray,
    parent_pose: np.ndarray,
    pre_place_m: np.ndarray,
    child_latent: np.ndarray | None = None,
    parent_latent: np.ndarray | None = None,
    parent_scale: np.ndarray | None = None,
    parent_rod: Rod | None = None,
) -> PlaceDemonstration:
    """A demonstration from both fitted objects at the placement, in one frame.

    ``*_completed``: the fits' canonical points (N, 3) in that frame; ``*_pose``: object -> frame
    (no scale); ``pre_place_m``: the start of the last motion minus the target, in that frame;
    ``parent_rod``: the rod the child hangs on, in that frame, where it does."""
    child_completed = np.asarray(child_completed, np.float64)
    parent_completed = np.asarray(parent_completed, np.float64)
    dist, _ = cKDTree(child_completed).query(parent_completed, k=1)
    near = np.flatnonzero(dist < CONTACT_M)
    if len(near) < 3:
        raise PlaceDemonstrationError(
            f"the {child} comes within {CONTACT_M * 100:.0f} cm of the {parent} at {len(near)} "
            "points (need 3): is it placed on it?"
        )
    kept = near[_farthest_point_order(parent_completed[near], MAX_PAIRS)]
    _, nb = cKDTree(child_completed).query(parent_completed[kept], k=NEIGHBOURS)  # (P, K)
    offsets = _local(parent_completed[kept], child_pose)[:, None, :] - _local(
        child_completed[nb.ravel()], child_pose
    ).reshape(*nb.shape, 3)
    parent_pose = np.asarray(parent_pose, np.float64)
    to_parent = np.linalg.inv(parent_pose)
    rod = np.zeros((0, 3)) if parent_rod is None else parent_rod.moved(to_parent).as_array()
    return PlaceDemonstration(
        name,
        child,
        parent,
        nb.astype(np.int64),
        offsets,
        kept.astype(np.int64),
        to_parent @ child_pose,
        parent_pose[:3, :3].T @ np.asarray(pre_place_m, np.float64),
        np.zeros(0) if child_latent is None else np.asarray(child_latent, np.float64),
        np.asarray(child_scale, np.float64),
        np.zeros(0) if parent_latent is None else np.asarray(parent_latent, np.float64),
        np.ones(3) if parent_scale is None else np.asarray(parent_scale, np.float64),
        {},
        _local(parent_completed[kept], parent_pose),
        rod,
    )


def kabsch_about(
    source: np.ndarray, target: np.ndarray, attitude: np.ndarray, axis: np.ndarray
) -> np.ndarray:
    """The rigid transform (4, 4) moving ``source`` (P, 3) closest to ``target`` (P, 3) in the
    least-squares sense whose rotation is ``attitude`` (3, 3) turned about ``axis`` (3,):
    one angle in closed form (maximise sum p . R a over the turn), then the translation.

    Why: a placement under gravity rests at the demonstrated attitude (a bottle stands, a bowl
    sits flat, a mug hangs with its body below). A free Kabsch fit tilts the child wherever the
    parent's fit is warped: a bottle was put into rendered open boxes 16-24 degrees off upright
    (the box's floor points bent by a fit from one side), and 9 of 10 tipped over; 1 of 10
    with the attitude kept (bench/placement.py, rendered frames, SYNTHETIC)."""
    u = axis / np.linalg.norm(axis)
    src_c, tgt_c = source.mean(0), target.mean(0)
    a = (source - src_c) @ attitude.T  # (P, 3) the source at the attitude, centred
    p = target - tgt_c
    along = a - np.outer(a @ u, u)
    c = float(np.sum(p * along))
    s = float(np.sum(p * np.cross(u, a)))
    theta = float(np.arctan2(s, c))
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    turn = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)  # Rodrigues
    out = np.eye(4)
    out[:3, :3] = turn @ attitude
    out[:3, 3] = tgt_c - out[:3, :3] @ src_c
    return out


@dataclass
class PlacementPrediction:
    pose: np.ndarray  # (4, 4) the child's target pose (child -> frame)
    motion: np.ndarray  # (4, 4) target pose · current pose⁻¹: what to do to the child
    pre_place: np.ndarray  # (4, 4) the child's pose where the last motion starts
    residual_m: float  # RMS of the Kabsch fit: how far the instances ask for another placement
    demonstration: str
    axis: np.ndarray | None = None  # (3,) the parent's up, where the child was put on its axis


def transfer_placement(
    demo: PlaceDemonstration,
    child_completed: np.ndarray,
    child_pose: np.ndarray,
    parent_completed: np.ndarray,
    parent_pose: np.ndarray,
    upright: bool = False,
    attitude: np.ndarray | None = None,
) -> PlacementPrediction:
    """Where the new child goes on the new parent (both fitted, in one frame). ``upright``
    (a parent standing on the table, fitted upright): the child keeps the attitude the
    demonstration gave it against the parent's vertical axis, and only its turn about that
    axis and its position are fitted (:func:`kabsch_about`). ``attitude`` (3, 3), where the
    caller knows the child's rotation already (hung on a rod seen in the frame): only the
    position is fitted."""
    if demo.child_neighbours.max() >= len(child_completed):
        raise PlaceDemonstrationError(
            f"placement demonstration {demo.name!r} indexes child point "
            f"{demo.child_neighbours.max()} but the {demo.child} model has {len(child_completed)}"
        )
    if demo.parent_indices.max() >= len(parent_completed):
        raise PlaceDemonstrationError(
            f"placement demonstration {demo.name!r} indexes parent point "
            f"{demo.parent_indices.max()} but the {demo.parent} model has {len(parent_completed)}"
        )
    local = _local(np.asarray(child_completed, np.float64), child_pose)  # (N, 3)
    virtual = (local[demo.child_neighbours] + demo.child_offsets).mean(
        axis=1
    )  # (P, 3), child frame
    target = np.asarray(parent_completed, np.float64)[demo.parent_indices]  # (P, 3)
    axis = None
    if attitude is not None:
        pose = np.eye(4)
        pose[:3, :3] = attitude
        pose[:3, 3] = target.mean(0) - attitude @ virtual.mean(0)
    elif upright:
        parent_rot = np.asarray(parent_pose, np.float64)[:3, :3]
        attitude = parent_rot @ demo.child_in_parent[:3, :3]  # the demonstrated one, here
        pose = kabsch_about(virtual, target, attitude, parent_rot[:, 2])
        lateral = demo.child_in_parent[:3, 3].copy()
        lateral[2] = 0.0
        if np.linalg.norm(lateral) < COAXIAL_M:
            # demonstrated on the parent's axis, so here too, at the height fitted: the fit
            # of the virtual points put rendered bowls 7-14 mm off their mug's axis (their
            # shapes are not the demonstrated ones), and those bowls slid off the rim
            up = axis = parent_rot[:, 2]
            origin = np.asarray(parent_pose, np.float64)[:3, 3] + parent_rot @ lateral
            pose[:3, 3] = origin + ((pose[:3, 3] - origin) @ up) * up
    else:
        pose = kabsch(virtual, target)
    moved = virtual @ pose[:3, :3].T + pose[:3, 3]
    residual = float(np.sqrt(np.mean(np.sum((moved - target) ** 2, axis=1))))
    pre = pose.copy()
    pre[:3, 3] += np.asarray(parent_pose, np.float64)[:3, :3] @ demo.pre_place_m
    return PlacementPrediction(
        pose, pose @ np.linalg.inv(child_pose), pre, residual, demo.name, axis
    )
