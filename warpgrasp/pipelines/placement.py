"""Placement on a frame: find the child and the parent, fit both as the demonstration's
categories, carry the demonstration over (models/placing), and pick a grasp on the child that
leaves the placement free (the gripper at the place pose must not run into the parent).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from ..frames import RGBDFrame
from ..models.grasping.collision import colliding_counts
from ..models.grasping.demonstration import DemonstrationError
from ..models.placing.demonstration import PlaceDemonstration
from ..models.placing.predict import predict_placement
from ..models.placing.selection import cross_prediction_errors
from ..results import Grasp, PlaceRequest, PlaceResult, Pose
from .clouds import mask_to_cloud
from .demonstrations import pick_object
from .shape import ShapedObject, ShapeStage, shaped_result

if TYPE_CHECKING:
    from .predict import Pipeline

RESIDUAL_SCALE_M = 0.01  # the score halves about every 7 mm of transfer residual


class PlacementError(ValueError):
    """A placement request that cannot be served; ``field`` names the request field at fault."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


def bundled_placements() -> list[PlaceDemonstration]:
    from ..models.zoo.place_demos import load_bundled_placements

    return load_bundled_placements()


def choose_demonstration(
    demos: list[PlaceDemonstration],
    child: str,
    parent: str,
    name: str | None,
    shapes: ShapeStage | None = None,
) -> PlaceDemonstration:
    """The demonstration named ``name``; else, of those for this child and parent, the one
    that predicts the others' placements best (models/placing/selection; with ``shapes``,
    whose models rebuild each demonstration's objects), else the first."""
    if name is not None:
        named = [d for d in demos if d.name == name]
        if not named:
            raise PlacementError(
                "demonstration",
                f"no placement demonstration {name!r}; known: {sorted(d.name for d in demos)}",
            )
        demo = named[0]
        if (demo.child, demo.parent) != (child, parent):
            raise PlacementError(
                "demonstration",
                f"{name!r} places a {demo.child} on a {demo.parent}, not a {child} on a {parent}",
            )
        return demo
    mine = [d for d in demos if (d.child, d.parent) == (child, parent)]
    if not mine:
        pairs = sorted({f"{d.child} on {d.parent}" for d in demos})
        raise PlacementError(
            "parent",
            f"no placement demonstration puts a {child} on a {parent}; known: {', '.join(pairs)}",
        )
    if len(mine) == 1 or shapes is None:
        return mine[0]
    errors = cross_prediction_errors(
        mine, shapes.fitters[child].model, shapes.fitters[parent].model
    )
    return mine[int(np.argmin(errors))]


def categories(shapes: ShapeStage, child: str, parent: str) -> tuple[str, str]:
    """The child's and the parent's categories, from a category name or a synonym."""
    child_cat, parent_cat = shapes.category_for(child), shapes.category_for(parent)
    if child_cat is None:
        raise PlacementError("child", f"no category {child!r}; known: {sorted(shapes.fitters)}")
    if parent_cat is None:
        raise PlacementError("parent", f"no category {parent!r}; known: {sorted(shapes.fitters)}")
    return child_cat, parent_cat


def _pick(
    shaped: list[ShapedObject], category: str, index: int | None, field: str, taken: int | None
) -> int:
    """The index of the object to use: the one asked for by id, else the best-scored one
    named ``category``."""
    if index is not None:
        if index >= len(shaped):
            raise PlacementError(
                f"{field}_id", f"object {index} is not in the frame (it has {len(shaped)} objects)"
            )
        if index == taken:
            raise PlacementError(
                f"{field}_id", f"object {index} is already the other object of the placement"
            )
        return index
    named = [i for i, s in enumerate(shaped) if s.label == category and i != taken]
    if not named:
        seen = ", ".join(sorted({s.label for s in shaped})) or "nothing"
        raise PlacementError(
            field, f"no {category} in the frame (seen: {seen}); name one by {field}_id"
        )
    return max(named, key=lambda i: shaped[i].cloud.score)


@dataclass
class FittedPair:
    """A child and a parent found in one frame and fitted as their categories."""

    child: ShapedObject
    parent: ShapedObject
    child_id: int  # their indices among the frame's objects
    parent_id: int
    up: np.ndarray | None  # the table's normal and offset, None without a table
    offset: float | None
    perception_s: float
    shape_s: float
    objects: list[ShapedObject]  # every object of the frame, shaped (the pair among them)


def fit_pair(
    pipeline: Pipeline,
    frame: RGBDFrame,
    child_cat: str,
    parent_cat: str,
    child_id: int | None,
    parent_id: int | None,
    seed: int = 0,
    pixels: tuple[tuple[int, int] | None, tuple[int, int] | None] = (None, None),
) -> FittedPair:
    """Find the child and the parent (by id, by a pixel on each, else the best-scored object
    of each category) and fit both as their categories."""
    t0 = time.perf_counter()
    shapes = pipeline.shapes
    seen = pipeline.perception(frame, None, None)
    t1 = time.perf_counter()
    for field, px in zip(("child", "parent"), pixels, strict=True):
        if px is not None:
            try:
                at = pick_object([o.mask for o in seen.objects], None, px)
            except DemonstrationError as exc:
                raise PlacementError(f"{field}_pixel", str(exc)) from None
            child_id, parent_id = (at, parent_id) if field == "child" else (child_id, at)
    up = seen.plane.normal if seen.plane is not None else None
    offset = seen.plane.offset if seen.plane is not None else None
    # only the two categories are named: what else is in the frame is no concern of the
    # placement, and naming it among every category was most of the time (measured 2.5-4.6 s
    # of 3.2-5.8 s on synthetic frames)
    shaped = shapes.shape_many(seen.objects, up, offset, [child_cat, parent_cat], seed=seed)
    ci = _pick(shaped, child_cat, child_id, "child", None)
    pi = _pick(shaped, parent_cat, parent_id, "parent", ci)
    # an object picked by id or pixel is fitted as the demonstration's category, whatever it
    # was named
    for i, cat in ((ci, child_cat), (pi, parent_cat)):
        if shaped[i].label != cat or shaped[i].fit is None:
            shaped[i] = shapes.shape_many(
                [replace(seen.objects[i], label=cat)], up, offset, seed=seed
            )[0]
    return FittedPair(
        shaped[ci], shaped[pi], ci, pi, up, offset, t1 - t0, time.perf_counter() - t1, shaped
    )


def rod_cloud(
    pipeline: Pipeline,
    frame: RGBDFrame,
    parent: ShapedObject,
    others: Sequence[np.ndarray] = (),
    up: np.ndarray | None = None,
    offset: float | None = None,
) -> np.ndarray:
    """The parent's cloud for finding the rod a demonstration hangs the child on: its whole
    mask (less the flying pixels), not eroded and not thinned, grown by what is attached to it
    in 3-D (``attached_parts``; ``others``: the masks of objects it must not take in). A
    rendered tree's 8-10 mm branches are 6-8 pixels wide at 0.9 m, and the object cloud's
    two-pixel erosion left little of them: on 12 rendered trees (bench/placement.py's frames,
    SYNTHETIC) 10 of their 28 branches were found in the object cloud, 16 with a one-pixel
    erosion, 20 with none (none spurious in any). With the attached parts, the 30 rendered
    procedural mug-on-tree frames placed 18 mugs where they had placed 16 (19 ms a frame)."""
    mask = parent.cloud.mask
    if up is not None and offset is not None:
        mask = attached_parts(frame, mask, others, up, offset)
    config = replace(pipeline.perception.cloud_config, erode_px=0, max_points=20000)
    cloud = mask_to_cloud(frame, mask, config)
    return parent.cloud.points if cloud is None else cloud.points


def other_masks(pair: FittedPair) -> list[np.ndarray]:
    """What the parent's rod cloud must not take in: the child, and the objects standing on the
    table beside the parent (not the pieces of it the segmenter cut off, which float)."""
    return [
        o.cloud.mask
        for k, o in enumerate(pair.objects)
        if k == pair.child_id or (k != pair.parent_id and _stands(o, pair.up, pair.offset))
    ]


def _stands(obj: ShapedObject, up: np.ndarray | None, offset: float | None) -> bool:
    """Does the object stand on the table (its lowest points within STANDS_M of it)? What
    does not is a piece of something (a branch the segmenter cut off) or rests on another."""
    if up is None or offset is None:
        return True
    return float(np.percentile(obj.cloud.points @ up + offset, 2)) < STANDS_M


STANDS_M = 0.02
ATTACHED_GAP_M = 0.01  # neighbouring pixels this close in 3-D are one surface
ATTACHED_ABOVE_M = 0.01  # ... when both stand this high above the table (not the table itself)
ATTACHED_REACH_PX = 120  # grown at most this far past the mask's box (640x480)


def attached_parts(
    frame: RGBDFrame, mask: np.ndarray, others: Sequence[np.ndarray], up: np.ndarray, offset: float
) -> np.ndarray:
    """``mask`` (H, W) with the surfaces attached to it in 3-D added: the pixels, above the
    table and in no mask of ``others``, joined to it through neighbouring pixels at most
    ATTACHED_GAP_M apart. Why: a thin part the segmenter left out (the outer half of a tree's
    branch: its eroded seeds vanish and region growth stops short) or cut off as a separate
    object. On the rendered mug-on-tree frames (SYNTHETIC) 3 of 5 trees whose mug was turned
    right but fell had the branch's outer part outside the tree's mask: unclaimed, or a third
    object."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from .segmentation.surface import organised_points

    h, w = mask.shape
    reach = round(ATTACHED_REACH_PX * w / 640)
    rows, cols = np.nonzero(mask)
    y0, y1 = max(0, rows.min() - reach), min(h, rows.max() + reach + 1)
    x0, x1 = max(0, cols.min() - reach), min(w, cols.max() + reach + 1)
    pts = organised_points(frame.depth_m[y0:y1, x0:x1], frame.camera, (y0, x0))  # (h', w', 3)
    with np.errstate(invalid="ignore"):
        free = (pts @ up + offset > ATTACHED_ABOVE_M) & np.isfinite(pts[..., 2])
    for other in others:
        free &= ~other[y0:y1, x0:x1]
    own = mask[y0:y1, x0:x1]
    free |= own & np.isfinite(pts[..., 2])
    index = np.arange(free.size).reshape(free.shape)
    pairs = []
    for a, b in (
        ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),  # right neighbours
        ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),  # lower neighbours
    ):
        near = np.linalg.norm(pts[a] - pts[b], axis=-1) <= ATTACHED_GAP_M
        near &= free[a] & free[b]
        pairs.append((index[a][near], index[b][near]))
    i = np.concatenate([p[0] for p in pairs])
    j = np.concatenate([p[1] for p in pairs])
    graph = coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(free.size, free.size))
    _, comp = connected_components(graph, directed=False)
    comp = comp.reshape(free.shape)
    joined = np.isin(comp, np.unique(comp[own & free])) & free
    out = mask.copy()
    out[y0:y1, x0:x1] |= joined
    return out


def place(
    pipeline: Pipeline, frame: RGBDFrame, request: PlaceRequest, demos: list[PlaceDemonstration]
) -> PlaceResult:
    """Serve one placement request on one frame."""
    t0 = time.perf_counter()
    shapes = pipeline.shapes
    child_cat, parent_cat = categories(shapes, request.child, request.parent)
    demo = choose_demonstration(demos, child_cat, parent_cat, request.demonstration, shapes)
    pair = fit_pair(
        pipeline, frame, child_cat, parent_cat, request.child_id, request.parent_id, request.seed
    )
    child, parent, ci, pi, up, offset = (
        pair.child, pair.parent, pair.child_id, pair.parent_id, pair.up, pair.offset,
    )  # fmt: skip
    assert child.fit is not None and parent.fit is not None
    timings = {"perception_ms": pair.perception_s * 1000, "shape_ms": pair.shape_s * 1000}
    if demo.rod is None:
        parent_seen = parent.cloud.points
    else:
        parent_seen = rod_cloud(pipeline, frame, parent, other_masks(pair), up, offset)
    placement = predict_placement(
        demo, child.fit, parent.fit, refine=request.refine,
        child_observed=child.cloud.points, parent_observed=parent_seen,
        viewpoint=np.zeros(3),  # the clouds are in the camera's frame
    )  # fmt: skip
    timings["placement_ms"] = (placement.seconds + placement.refine_seconds) * 1000
    t2 = time.perf_counter()
    child_res, parent_res = shaped_result(child, ci), shaped_result(parent, pi)
    grasp, place_pose, pre_pose, reason = _placing_grasp(
        pipeline,
        frame,
        child,
        parent,
        placement.motion,
        placement.pre_place @ np.linalg.inv(child.fit.pose),
        up,
        offset,
    )
    timings["grasp_ms"] = (time.perf_counter() - t2) * 1000
    score = min(child_res.score, parent_res.score) * float(
        np.exp(-placement.residual_m / RESIDUAL_SCALE_M)
    )
    result = PlaceResult(
        frame_id=frame.frame_id or uuid.uuid4().hex[:12],
        child=child_res,
        parent=parent_res,
        demonstration=demo.name,
        target_pose=Pose.from_matrix(placement.pose),
        relative_pose=Pose.from_matrix(np.linalg.inv(parent.fit.pose) @ placement.pose),
        motion=Pose.from_matrix(placement.motion),
        grasp=grasp,
        place_pose=None if place_pose is None else Pose.from_matrix(place_pose),
        pre_place_pose=None if pre_pose is None else Pose.from_matrix(pre_pose),
        no_grasp_reason=reason,
        score=round(score, 4),
        residual_m=placement.residual_m,
        refined_m=placement.refined_m,
        penetration_m=placement.penetration_m,
    )
    if frame.camera.extrinsics is not None:
        ext = frame.camera.extrinsics
        for obj in (result.child, result.parent):
            obj.set_world(ext)
        result.target_pose_world = Pose.from_matrix(ext @ placement.pose)
        if place_pose is not None and pre_pose is not None:
            result.place_pose_world = Pose.from_matrix(ext @ place_pose)
            result.pre_place_pose_world = Pose.from_matrix(ext @ pre_pose)
    timings["total_ms"] = (time.perf_counter() - t0) * 1000
    result.timings_ms = timings
    return result


def _placing_grasp(
    pipeline: Pipeline,
    frame: RGBDFrame,
    child: ShapedObject,
    parent: ShapedObject,
    motion: np.ndarray,
    pre_motion: np.ndarray,
    up: np.ndarray | None,
    offset: float | None,
) -> tuple[Grasp | None, np.ndarray | None, np.ndarray | None, str | None]:
    """The best pick grasp whose gripper, carried with the child to the place and pre-place
    poses, stays clear of the parent (as fitted and as seen): a mug hung by its handle is not
    held by its handle."""
    from .predict import _near

    scene = pipeline._scene_points(frame, up, offset)
    others = scene[~_near(scene, child.cloud.points)]
    view = child.cloud.points.mean(0) / np.linalg.norm(child.cloud.points.mean(0))
    cands = pipeline.grasps.grasps(child, others, up, offset, view)
    if not cands:
        return (
            None,
            None,
            None,
            pipeline.grasps.no_grasp_reason(child, up, view) or "no grasp on the child",
        )
    assert parent.fit is not None
    parent_points = np.vstack(
        [parent.fit.completed[:: max(1, len(parent.fit.completed) // 4000)], parent.cloud.points]
    )
    poses = np.stack([c.pose for c in cands])  # (C, 4, 4)
    widths = np.array([c.width_m for c in cands])
    at_place = colliding_counts(motion @ poses, widths, pipeline.grasps.gripper, parent_points)
    at_pre = colliding_counts(pre_motion @ poses, widths, pipeline.grasps.gripper, parent_points)
    for c, n_place, n_pre in zip(cands, at_place, at_pre, strict=True):
        if n_place == 0 and n_pre == 0:
            grasp = Grasp(
                pose=Pose.from_matrix(c.pose), width_m=c.width_m, score=c.score, source=c.source,
                score_parts={k: round(v, 4) for k, v in c.parts.items()},
            )  # fmt: skip
            return grasp, motion @ c.pose, pre_motion @ c.pose, None
    return (
        None,
        None,
        None,
        f"each of the {len(cands)} grasps on the {child.label} runs into the {parent.label} at the placement",
    )
