"""Placement demonstrations from the user: a frame with the child already placed on the parent
(a mug hung on its tree, a bowl on a mug), or a frame before the placement plus the child's
motion to it. Both objects are fitted as ``/v1/place`` fits them, the placement is recorded on
those fits (models/placing), and the file goes in its own folder beside the grasp
demonstrations, from where ``/v1/place`` chooses between demonstrations of one task."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..frames import FrameError, RGBDFrame, parse_pose
from ..models.placing.demonstration import (
    PlaceDemonstration,
    PlaceDemonstrationError,
    record_placement,
    transfer_placement,
)
from ..models.placing.rods import ON_ROD_M, Rod, find_rods, rod_touched
from ..models.placing.selection import surface_gap_m
from .demonstrations import DemonstrationStore
from .placement import FittedPair, PlacementError, categories, fit_pair, other_masks, rod_cloud

if TYPE_CHECKING:
    from .predict import Pipeline

# a recording whose second fits predict it back worse than this is kept, with a warning:
# the best of SELF_CHECK_SEEDS' searches: 1.1-4.2 mm for a rendered bowl set on a mug by its
# motion, 5.4-6.9 mm for one recorded from a frame of it resting there (the bowl hides the
# mug's top, and the mug is fitted badly); see record_place_demonstration. Since masks give
# the table at their rims back (segmentation/rims.py) the two overlap: 1.6-6.1 mm over five
# draws of the clouds against 3.4-4.3 over three (the good one 5.3 mm on 2026-12-21, with
# whole clouds and mug fits swept in yaw). A known defect, kept as a strict xfail
# (tests/test_place_e2e.py): this check warns on some good recordings and misses that one.
SELF_ERROR_WARN_MM = 5.0
SELF_CHECK_SEEDS = (1, 2, 3)  # the independent searches a recording is checked by
PRE_PLACE_M = 0.05  # without a given pre-place offset, the last motion starts this far back
# a mug's handle around the branch it hangs on: 1.9-5.9% of the fitted mug's points within
# ON_ROD_M of the branch's axis on rendered trees, 0.1-0.3% near the tree's other branches
ROD_CHILD_SHARE = 0.01
# ... and as many above the axis as below it, at least this share each: a hung mug 303 and 458
# of 761, a rendered bowl set on a mug over its handle (found as a rod) 109 and 0
ROD_ENCLOSED = 0.1
PLACEMENTS_FOLDER = "placements"  # under the grasp demonstrations' folder


def placement_store(demonstrations_dir: str | Path) -> DemonstrationStore[PlaceDemonstration]:
    """The user's placement demonstrations: ``placements/`` in the demonstrations folder."""
    return DemonstrationStore(
        Path(demonstrations_dir).expanduser() / PLACEMENTS_FOLDER,
        PlaceDemonstration.load,
        PlaceDemonstrationError,
    )


def _demonstrated_rod(
    pipeline: Pipeline,
    frame: RGBDFrame,
    pair: FittedPair,
    child_placed: np.ndarray,
) -> Rod | None:
    """The rod of the parent seen in ``frame`` that the placed child (its fitted points (N, 3)
    at the placement) hangs on: the one at least ROD_CHILD_SHARE of the child's points lie
    on, above and below its axis (a mug's handle around a tree's branch); None for a
    placement that is not on a rod (a bowl on a mug's rim) or a parent not fitted upright.

    Why the child's points and not the parent's: the parent's points near the child are its
    post and base as much as the branch (2,000-2,600 of them within CONTACT_M of a mug hung on
    a rendered tree, 350-360 on the branch), and a fitted tree's branches need not be where
    the seen ones are; the handle closes around the seen rod whatever the fit."""
    parent, up = pair.parent, pair.up
    if up is None or parent.fit is None or parent.fit.mode != "upright":
        return None
    others = other_masks(pair)  # the child among them: placed, it hangs on the parent
    cloud = rod_cloud(pipeline, frame, parent, others, up, pair.offset)
    rods = find_rods(cloud, up, np.zeros(3))  # the camera's frame
    least = max(5, int(np.ceil(ROD_CHILD_SHARE * len(child_placed))))
    rod = rod_touched(rods, child_placed, least)
    if rod is None:
        return None
    # hung on it, the child closes around the rod: its points near the axis lie above it and
    # below it (a handle's arc over a branch, the body under it); a bowl resting over a mug's
    # handle has none below
    near = child_placed[rod.distance(child_placed) < ON_ROD_M]
    lift = np.asarray(up, np.float64) - (up @ rod.direction) * rod.direction
    side = (near - rod.root) @ (lift / np.linalg.norm(lift))
    enclosed = min(int((side < 0).sum()), int((side > 0).sum()))
    return rod if enclosed >= ROD_ENCLOSED * len(near) else None


def record_place_demonstration(
    pipeline: Pipeline,
    frame: RGBDFrame,
    child: str,
    parent: str,
    name: str,
    child_pixel: tuple[int, int] | None = None,
    parent_pixel: tuple[int, int] | None = None,
    motion: Any = None,
    pre_place_m: Any = None,
    world: bool = False,
) -> PlaceDemonstration:
    """Fit the child and the parent in ``frame`` and record the placement.

    ``motion``: None when the frame shows the child placed; else the child's motion from where
    it is in the frame to its placement (a 4x4 or pose object, camera frame, or world frame
    with ``world`` and the frame's extrinsics). ``pre_place_m``: where the last motion starts,
    from the placement (x, y, z metres, the same frame); default 5 cm back along the motion's
    translation, or 5 cm up from the table for a frame of the placement itself."""
    child_cat, parent_cat = categories(pipeline.shapes, child, parent)
    ext = frame.camera.extrinsics
    if world and ext is None:
        raise PlacementError("frame_of_pose", "a world-frame motion needs camera.extrinsics")
    to_camera = np.eye(4) if not world else np.linalg.inv(ext)  # type: ignore[arg-type]
    move = np.eye(4)
    if motion is not None:
        try:
            move = parse_pose(motion, "motion")
        except FrameError as exc:
            raise PlacementError("motion", str(exc).split(": ", 1)[-1]) from None
        if world:
            move = to_camera @ move @ np.linalg.inv(to_camera)
    pre = _pre_place(pre_place_m, move, to_camera)
    pair = fit_pair(
        pipeline, frame, child_cat, parent_cat, None, None, 0, (child_pixel, parent_pixel)
    )
    c_fit, p_fit = pair.child.fit, pair.parent.fit
    assert c_fit is not None and p_fit is not None
    if motion is None and pair.up is not None and pre_place_m is None:
        pre = pair.up * PRE_PLACE_M
    wanted = c_fit.completed @ move[:3, :3].T + move[:3, 3]  # the child's fit, placed
    rod = _demonstrated_rod(pipeline, frame, pair, wanted)
    try:
        demo = record_placement(
            name,
            child_cat,
            parent_cat,
            wanted,
            move @ c_fit.pose,
            c_fit.scale,
            p_fit.completed,
            p_fit.pose,
            pre,
            c_fit.latent,
            p_fit.latent,
            p_fit.scale,
            rod,
        )
    except PlaceDemonstrationError as exc:
        raise PlacementError("demonstration", str(exc)) from None
    # the paper's check of a demonstration: predict it back from a second, independent
    # search for both objects (perception, naming and fits again, another seed; refitting the
    # same clouds from the first names measured 2.7 mm where this gives 11.3 for a bowl hiding
    # its mug's top: the independent search is what finds a frame that pins nothing down).
    # One search is a noisy check: for a rendered bowl recorded onto its mug (the e2e test),
    # five draws of the same clouds gave 1.1-9.7 mm a search. The best of three searches is
    # kept: a frame that pins the placement down is reproduced by one of them (1.1-4.2 mm on
    # those five draws; medians 2.8-6.7), one that does not by none (the bowl set on the mug,
    # hiding its top: 5.4-6.9 mm on three draws, medians 8.1-8.7). Those figures are from
    # before the rim step; since, the two overlap (see SELF_ERROR_WARN_MM).
    errors = [
        _self_error(pipeline, frame, demo, wanted, child_cat, parent_cat, pair, seed)
        for seed in SELF_CHECK_SEEDS
    ]
    demo.metadata.update(
        {
            "source": "user",
            "self_error_mm": round(min(errors) * 1000, 2),
            "self_errors_mm": [round(e * 1000, 2) for e in errors],
            "frame_id": frame.frame_id,
            "child_id": pair.child_id,
            "parent_id": pair.parent_id,
            "placed_in_frame": motion is None,
            "on_rod": rod is not None,  # carried by the rod seen where one is (models/placing/rods)
            "child_fit_observed_mm": round(c_fit.observed_chamfer_m * 1000, 2),
            "parent_fit_observed_mm": round(p_fit.observed_chamfer_m * 1000, 2),
        }
    )
    if demo.metadata["self_error_mm"] > SELF_ERROR_WARN_MM:
        demo.metadata["warning"] = (
            f"a second fit of both objects puts the {child_cat} "
            f"{demo.metadata['self_error_mm']:.1f} mm from this placement: the frame pins it "
            "down poorly (one object hiding the other?); a recording from the frame before, "
            "with the motion, is usually better"
        )
    return demo


def _self_error(
    pipeline: Pipeline,
    frame: RGBDFrame,
    demo: PlaceDemonstration,
    wanted: np.ndarray,
    child_cat: str,
    parent_cat: str,
    pair: FittedPair,
    seed: int,
) -> float:
    """How far (m) the demonstration, predicted back from a fresh search of both objects
    (``seed``), puts the frame's child (``pair``'s first fit) from ``wanted``, where it was
    placed."""
    assert pair.child.fit is not None
    again = fit_pair(pipeline, frame, child_cat, parent_cat, pair.child_id, pair.parent_id, seed)
    assert again.child.fit is not None and again.parent.fit is not None
    back = transfer_placement(
        demo, again.child.fit.completed, again.child.fit.pose, again.parent.fit.completed,
        again.parent.fit.pose, again.parent.fit.mode == "upright",  # as /v1/place predicts
    )  # fmt: skip
    # where the child in the frame would go, by the second fits, against where it was put
    predicted = pair.child.fit.completed @ back.motion[:3, :3].T + back.motion[:3, 3]
    return float(surface_gap_m(predicted, wanted))


def _pre_place(value: Any, move: np.ndarray, to_camera: np.ndarray) -> np.ndarray:
    """The pre-place offset in the camera frame: the given one, else back along the motion."""
    if value is not None:
        try:
            v = np.asarray(value, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise PlacementError("pre_place", "must be three numbers, metres") from None
        if not np.isfinite(v).all() or np.linalg.norm(v) > 1.0:
            raise PlacementError("pre_place", "must be finite and at most 1 m long")
        return to_camera[:3, :3] @ v
    t = move[:3, 3]
    n = float(np.linalg.norm(t))
    return np.zeros(3) if n < 1e-9 else -t / n * PRE_PLACE_M
