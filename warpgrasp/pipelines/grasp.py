"""The grasp stage: transfer every demonstration of an object's category (interaction
warping), add model-free antipodal grasps from the observed cloud, reject grasps that hit the
table or the scene, and rank the rest, best first."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..models.grasping.collision import below_plane, box_counts, colliding_counts
from ..models.grasping.demonstration import Demonstration, transfer
from ..models.grasping.gripper import ROBOTIQ_2F85, Gripper, box_corners, points_in_box
from ..models.grasping.model_free import (
    CLEARANCE_M,
    leaning_grasps,
    model_free_grasps,
    narrowest_span,
)
from .clouds import voxel_downsample
from .shape import ShapedObject

SCENE_VOXEL_M = 0.005  # the obstacle points' spacing (the scene's, see Pipeline._scene_points)


WORST_SELF_ERROR_MM = 25.0  # the ranking's cap on a demonstration's self-prediction error


def self_error_mm(metadata: dict) -> float:
    """A user demonstration's self-prediction error for ranking: its recorded figure, or the
    worst the ranking counts when it has none (its self-check transfer failed; files of older
    versions wrote that as infinity)."""
    err = metadata.get("self_error_mm", 0.0)
    if err is None or not np.isfinite(float(err)):
        return WORST_SELF_ERROR_MM
    return float(err)


@dataclass
class Candidate:
    pose: np.ndarray  # gripper -> camera
    width_m: float
    source: str
    score: float = 0.0
    parts: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class GraspConfig:
    max_grasps: int = 10
    collision_points: int = 3  # more scene points than this inside the gripper: a collision
    poor_fit_mm: float = (
        4.0  # above this observed distance the fit is not trusted: geometric grasps too
    )
    # The way in must be clear too: the open gripper (width + open_margin_m) is checked at
    # these distances back along the approach, where a robot starts its final straight move.
    approach_m: tuple[float, ...] = (0.05, 0.10)
    open_margin_m: float = 0.02


def geometric_grasps(
    points: np.ndarray,
    up: np.ndarray,
    gripper: Gripper,
    margin: float = CLEARANCE_M,
    view: np.ndarray | None = None,
    leaning: bool = False,
) -> list[Candidate]:
    """Model-free grasps from an object's points (see model_free.py): from above, from the
    side and on the rim; source "geometric.<family>". ``view``: the viewing direction, for
    the points of a partial view (not a completed shape). With ``leaning``, the grasps from
    above leaning away from the vertical instead (``leaning_grasps``)."""
    found = model_free_grasps(points, up, gripper, margin, view)
    if leaning:
        found = leaning_grasps(found)
    return [Candidate(pose, width, f"geometric.{family}") for pose, width, family in found]


def is_geometric(c: Candidate) -> bool:
    return c.source.startswith("geometric")


def _up_or_camera(up: np.ndarray | None) -> np.ndarray:
    """The table's up, or without a table the camera's -y."""
    return up if up is not None else np.array([0.0, -1.0, 0.0])


def _poses_widths(cands: list[Candidate]) -> tuple[np.ndarray, np.ndarray]:
    """The candidates' poses (C, 4, 4) and widths (C,), for the batched checks."""
    return np.stack([c.pose for c in cands]), np.array([c.width_m for c in cands])


class GraspStage:
    def __init__(
        self,
        demonstrations: dict[str, list[Demonstration]],
        gripper: Gripper = ROBOTIQ_2F85,
        config: GraspConfig = GraspConfig(),
    ):
        self.demos = demonstrations
        self.gripper = gripper
        self.config = config

    def candidates(
        self, obj: ShapedObject, up: np.ndarray | None, view_dir: np.ndarray | None = None
    ) -> list[Candidate]:
        cands: list[Candidate] = []
        if obj.fit is not None:
            categories = dict.fromkeys(
                [obj.fit.model_name, obj.label]
            )  # the model's, then a detector's name
            for demo in [d for c in categories for d in self.demos.get(c, [])]:
                t = transfer(demo, obj.fit.completed, self.gripper)
                if t is not None and demo.metadata.get("source") == "user":
                    extra = {"user": 1.0, "self_error_mm": self_error_mm(demo.metadata)}
                    cands.append(
                        Candidate(
                            t.pose,
                            t.width_m,
                            demo.name,
                            parts={"kabsch_residual_mm": t.residual_m * 1000, **extra},
                        )
                    )
                elif t is not None:
                    cands.append(
                        Candidate(
                            t.pose,
                            t.width_m,
                            demo.name,
                            parts={"kabsch_residual_mm": t.residual_m * 1000},
                        )
                    )
        poor = obj.fit is None or obj.fit.observed_chamfer_m * 1000 > self.config.poor_fit_mm
        if poor or not cands:
            cands += self._geometric(obj.cloud.points, up, view_dir)
        return cands

    def _geometric(
        self,
        points: np.ndarray,
        up: np.ndarray | None,
        view_dir: np.ndarray | None = None,
        leaning: bool = False,
    ) -> list[Candidate]:
        """Model-free grasps of ``points``; without a table, "up" is the camera's -y.
        ``view_dir`` for the points of a partial view (what was seen, not a completed shape);
        ``leaning``: the top grasps leaning (``geometric_grasps``)."""
        return geometric_grasps(
            points, _up_or_camera(up), self.gripper, view=view_dir, leaning=leaning
        )

    def grasps(
        self,
        obj: ShapedObject,
        scene_points: np.ndarray,
        up: np.ndarray | None,
        offset: float | None,
        view_dir: np.ndarray | None = None,
    ) -> list[Candidate]:
        """Feasible grasps for one object, best first. scene_points: everything observed (camera
        frame), other objects included; the object's own completed shape is checked too."""
        # the object itself is an obstacle too, as fitted and as seen: where the fit is a few
        # millimetres narrower than the object, a finger would land on top of it
        seen = obj.cloud.points
        own = seen if obj.fit is None else np.vstack([seen, obj.fit.completed])
        # at the scene's 5 mm voxels: the dense completed shape (~11k points) made the
        # collision checks most of the grasp stage's time, and a point count means the same
        # for every obstacle; at 2 mm to place a finger against the object itself
        obstacles = np.vstack([scene_points, voxel_downsample(own, SCENE_VOXEL_M)[0]])
        own_fine = voxel_downsample(own, 0.002)[0]
        cands = self.candidates(obj, up, view_dir)
        kept = self._feasible(cands, obj, obstacles, own_fine, up, offset, view_dir)
        if not kept and not any(is_geometric(c) for c in cands):
            # every transferred grasp is blocked here (a neighbour, the table): the object is
            # still graspable, so try model-free ones, from the completed shape (a partial
            # view's extents underestimate the width)
            completed = obj.fit.completed if obj.fit is not None else seen
            geometric = self._geometric(completed, up)
            kept = self._feasible(geometric, obj, obstacles, own_fine, up, offset, view_dir)
        if not kept and obj.fit is not None:
            # the completed shape may be the wrong category's (a cup fitted as a bowl is too
            # wide for the stroke): what was seen of it is the last resort
            from_seen = self._geometric(seen, up, view_dir)
            kept = self._feasible(from_seen, obj, obstacles, own_fine, up, offset, view_dir)
        # every upright grasp is blocked (a taller neighbour over the palm): the top grasps
        # leaning away, of the completed shape, then of what was seen
        shapes = [(obj.fit.completed, None)] if obj.fit is not None else []
        for points, view in [*shapes, (seen, view_dir)]:
            if kept:
                break
            lean = self._geometric(points, up, view, leaning=True)
            kept = self._feasible(lean, obj, obstacles, own_fine, up, offset, view_dir)
        # a user's demonstrations first whatever their scores (a bonus alone did not keep them
        # there: one whose self-check refit turned the mug 220 deg, 84 mm, fell behind the
        # bundled rim grasp), then by score
        kept.sort(key=lambda c: (not c.parts.get("user"), -c.score))
        return kept[: self.config.max_grasps]

    def no_grasp_reason(
        self, obj: ShapedObject, up: np.ndarray | None, view_dir: np.ndarray | None = None
    ) -> str:
        """Why ``grasps`` found nothing for ``obj``, in words a robot team can act on: the
        object is wider than the stroke everywhere (its completed shape, or what was seen), or
        grasps exist within the stroke but every one is blocked. The same inputs as
        ``grasps``: the completed shape when fitted, else what was seen."""
        if obj.fit is not None:
            shape, span = "completed shape", narrowest_span(obj.fit.completed, _up_or_camera(up))
        else:
            shape = "seen part"
            span = narrowest_span(obj.cloud.points, _up_or_camera(up), view_dir)
        stroke = self.gripper.stroke_m
        if span + CLEARANCE_M > stroke:
            return (
                f"too wide to close across: its {shape} spans at least {span * 1000:.0f} mm at "
                f"every angle, {(span + CLEARANCE_M) * 1000:.0f} mm with the fingers' clearance, and "
                f"the {self.gripper.name} opens {stroke * 1000:.0f} mm; no grasp on a rim or "
                "edge was clear either"
            )
        return (
            f"every grasp within the {self.gripper.name}'s {stroke * 1000:.0f} mm stroke "
            "collides with the table, a neighbour or the object itself, or its way in is blocked"
        )

    def _feasible(
        self,
        cands: list[Candidate],
        obj: ShapedObject,
        obstacles: np.ndarray,
        own: np.ndarray,
        up: np.ndarray | None,
        offset: float | None,
        view_dir: np.ndarray | None,
    ) -> list[Candidate]:
        """The candidates that keep off the table and the obstacles (``own``: the object's
        own points, which a grasp may be adjusted to clear), scored."""
        if not cands:
            return []
        limit = self.config.collision_points
        own_hits = box_counts(*_poses_widths(cands), self.gripper, own)
        placed: list[Candidate] = []
        for k, cand in enumerate(cands):
            c: Candidate | None = cand
            # most grasps clear the object itself: only the others are adjusted, one by one
            if own_hits["palm"][k] > limit:
                c = self._back_off_palm(cand, own, 0.004)
            if c is not None and (
                c is not cand
                or max(own_hits["finger_left"][k], own_hits["finger_right"][k]) > limit
            ):
                c = self._clear_fingers(c, own)
            if c is None:
                continue
            if up is not None and offset is not None:
                if c.pose[:3, 2] @ up > 0.2:  # approaching from below the table
                    continue
                if below_plane(c.pose, self.gripper, c.width_m, up, offset):
                    c = self._lifted_off_table(c, up, offset)
            if c is not None:
                placed.append(c)
        if not placed:
            return []
        hits = colliding_counts(*_poses_widths(placed), self.gripper, obstacles)
        free = [(c, int(h)) for c, h in zip(placed, hits, strict=True) if h <= limit]
        blocked = [c for c, h in zip(placed, hits, strict=True) if h > limit]
        free += self._backed_off_obstacles(blocked, obstacles)
        clear = self._approach_clear([c for c, _ in free], obstacles, up, offset)
        kept = []
        for (c, h), ok in zip(free, clear, strict=True):
            if ok:
                self._score(c, obj, up, view_dir, h)
                kept.append(c)
        return kept

    def _backed_off_obstacles(
        self, cands: list[Candidate], obstacles: np.ndarray
    ) -> list[tuple[Candidate, int]]:
        """Blocked grasps backed off along their approach, in steps of 5 mm up to half the pad
        depth, to the first position where they are clear: fingertips that would dig into what
        an object stands on (an eraser on a box, a shaker in a bowl) still leave the pads half
        on it. Each with its collision count; the rest are dropped."""
        steps = np.arange(0.005, self.gripper.pad_depth_m / 2 + 1e-9, 0.005)
        if not cands or len(steps) == 0:
            return []
        poses, widths = _poses_widths(cands)
        shifted = np.repeat(poses, len(steps), axis=0)  # (C * S, 4, 4), steps fastest
        shifted[:, :3, 3] -= shifted[:, :3, 2] * np.tile(steps, len(cands))[:, None]
        hits = colliding_counts(shifted, np.repeat(widths, len(steps)), self.gripper, obstacles)
        hits = hits.reshape(len(cands), len(steps))
        out = []
        for k, (c, row) in enumerate(zip(cands, hits, strict=True)):
            ok = np.flatnonzero(row <= self.config.collision_points)
            if len(ok):
                j = int(ok[0])
                parts = {**c.parts, "cleared_mm": float(steps[j]) * 1000}
                moved = Candidate(shifted[k * len(steps) + j], c.width_m, c.source, c.score, parts)
                out.append((moved, int(row[j])))
        return out

    def _clear_fingers(
        self, c: Candidate, own: np.ndarray, clearance: float = 0.004
    ) -> Candidate | None:
        """Open and re-centre a grasp whose finger would land on the object itself (``own``:
        its seen and completed points): a transferred grasp is as wide as the fitted shape,
        which can be a few millimetres narrower or off-centre than what was seen. The pads
        then straddle everything between and under the fingers, ``clearance`` either side.
        Unchanged when the fingers are clear; None when the opening this needs exceeds the
        stroke."""
        g = self.gripper
        boxes = g.boxes(c.width_m)
        hit = [points_in_box(own, c.pose, boxes[n]).sum() for n in ("finger_left", "finger_right")]
        if max(hit) <= self.config.collision_points:
            return c
        local = (own - c.pose[:3, 3]) @ c.pose[:3, :3]  # (P, 3) in the grasp frame
        finger = boxes["finger_right"]
        slab = (
            (np.abs(local[:, 1]) <= finger.half[1])
            & (np.abs(local[:, 2] - finger.centre[2]) <= finger.half[2])
            & (np.abs(local[:, 0]) <= c.width_m / 2 + g.finger_thickness_m)
        )
        lo, hi = local[slab, 0].min() - clearance, local[slab, 0].max() + clearance
        if hi - lo > g.stroke_m:
            return None
        pose = c.pose.copy()
        pose[:3, 3] += pose[:3, 0] * ((lo + hi) / 2)
        parts = {**c.parts, "opened_mm": (hi - lo - c.width_m) * 1000}
        return Candidate(pose, float(hi - lo), c.source, c.score, parts)

    def _back_off_palm(self, c: Candidate, own: np.ndarray, clearance: float) -> Candidate | None:
        """A grasp pushed so deep that the palm meets the object's top (a rim grasp on a
        taller object than the fitted one) backs off along its approach until the palm clears
        it, as long as the pads keep half their depth on the object; None when that is not
        enough. Unchanged when the palm is clear."""
        palm = self.gripper.boxes(c.width_m)["palm"]
        inside = points_in_box(own, c.pose, palm)
        if inside.sum() <= self.config.collision_points:
            return c
        depth = (own[inside] - c.pose[:3, 3]) @ c.pose[:3, 2]  # along the approach
        face = palm.centre[2] + palm.half[2]  # the palm's face towards the fingers
        back = float(face - depth.min()) + clearance
        if back > self.gripper.pad_depth_m / 2:
            return None
        pose = c.pose.copy()
        pose[:3, 3] -= pose[:3, 2] * back
        return Candidate(
            pose, c.width_m, c.source, c.score, {**c.parts, "backed_off_mm": back * 1000}
        )

    def _approach_clear(
        self,
        cands: list[Candidate],
        obstacles: np.ndarray,
        up: np.ndarray | None,
        offset: float | None,
    ) -> list[bool]:
        """Per candidate: no collision for the open gripper on its straight way in."""
        if not cands:
            return []
        backs = self.config.approach_m
        poses, widths = [], []
        for c in cands:
            opening = min(self.gripper.stroke_m, c.width_m + self.config.open_margin_m)
            for back in backs:
                pose = c.pose.copy()
                pose[:3, 3] -= c.pose[:3, 2] * back
                poses.append(pose)
                widths.append(opening)
        hits = colliding_counts(np.stack(poses), np.array(widths), self.gripper, obstacles)
        ok = np.asarray((hits <= self.config.collision_points).reshape(len(cands), -1).all(1))
        if up is not None and offset is not None:
            on_table = [
                not below_plane(p, self.gripper, w, up, offset)
                for p, w in zip(poses, widths, strict=True)
            ]
            ok &= np.array(on_table).reshape(len(cands), -1).all(1)
        return [bool(v) for v in ok.tolist()]

    def _lifted_off_table(
        self, c: Candidate, up: np.ndarray, offset: float, clearance: float = 0.004
    ) -> Candidate | None:
        """A grasp from above whose fingertips would dig into the table (a plate's rim, a low
        box) backs off along its approach until they clear it, as long as the pads keep at
        least half their depth on the object; None when that is not enough."""
        down = float(-c.pose[:3, 2] @ up)  # how much the approach points at the table
        if down < 0.5:
            return None
        lowest = min(
            float((box_corners(c.pose, b) @ up + offset).min())
            for b in self.gripper.boxes(c.width_m).values()
        )
        back = (clearance - lowest) / down
        if back > self.gripper.pad_depth_m / 2:
            return None
        pose = c.pose.copy()
        pose[:3, 3] -= c.pose[:3, 2] * back
        parts = {**c.parts, "lifted_mm": back * 1000}
        return Candidate(pose, c.width_m, c.source, c.score, parts)

    def _score(
        self,
        c: Candidate,
        obj: ShapedObject,
        up: np.ndarray | None,
        view_dir: np.ndarray | None,
        hits: int,
    ) -> None:
        held = points_in_box(obj.cloud.points, c.pose, self.gripper.closing_region(c.width_m)).sum()
        straddle = min(
            1.0, held / 30.0
        )  # observed points between the pads: the fingers straddle the object
        fit_mm = obj.fit.observed_chamfer_m * 1000 if obj.fit is not None else 5.0
        fit = float(np.exp(-fit_mm / 3.0))
        top_down = float(-c.pose[:3, 2] @ up) if up is not None else 0.0
        toward_camera = float(c.pose[:3, 2] @ view_dir) if view_dir is not None else 0.0
        clearance = 1.0 - min(1.0, hits / max(1, self.config.collision_points + 1))
        c.parts.update(
            {
                "straddle": straddle,
                "fit": fit,
                "top_down": top_down,
                "view": toward_camera,
                "clearance": clearance,
            }
        )
        c.score = (
            0.4 * straddle
            + 0.25 * fit
            + 0.15 * max(0.0, top_down)
            + 0.1 * max(0.0, toward_camera)
            + 0.1 * clearance
            - (0.1 if is_geometric(c) else 0.0)
        )
        # a user's demonstration is what they asked for: ahead of the bundled ones (``grasps``
        # sorts them first), ranked among themselves by how well each predicts itself (the
        # paper's heuristic)
        if c.parts.get("user"):
            c.score += 0.1 - 0.002 * min(WORST_SELF_ERROR_MM, c.parts.get("self_error_mm", 0.0))
