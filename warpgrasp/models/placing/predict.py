"""A placement from two fitted objects: the demonstration's transfer (interaction warping),
then the smallest translation that takes the child out of the parent where the warped shapes
overlap (the original stops after the transfer); a child put on the parent's axis (a bowl on
a mug, a bottle in a box) is then let go RELEASE_CLEARANCE_M above that contact.

Where the demonstration hangs the child on a rod (a mug on a tree's branch) and the rod is seen
in the parent's cloud, the contact is carried to the seen rod instead of the fitted parent,
and the refinement threads the child on that rod (models/placing/rods.py): the fitted tree is
worst exactly at its branches. Measured on bench/placement.py's first 20 mug-on-tree trials
of each kind (SYNTHETIC, 2026-12-17, with the refinement): clean full clouds, procedural mugs
upright 11/20 placed against 6/20 by the fitted tree, tilted 6/20 against 7/20, the REAL mug
meshes upright 17/20 against 15/20; rendered frames through the pipeline 4/12 against 3/12."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..shape.inference import ShapeFit
from .contact import Contact, Surface
from .demonstration import PlaceDemonstration, transfer_placement
from .local_fit import align_region
from .rods import ON_ROD_M, Rod, find_rods, nearest_in_azimuth, rod_move, threading_offset

REFINE_POINTS = 6000  # surface points per object for the refinement (about 3 mm apart on a tree)
# A refinement is a small correction: one that must move the child further than this to clear
# the overlap is not kept (the two fits disagree more than a nudge can mend; the transfer stands
# and its overlap is reported)
REFINE_MAX_M = 0.02
# A child put on the parent's axis is let go this far above where its fitted shape clears the
# parent's: the fits are off by millimetres where they touch (a bowl's underside is hidden
# from a camera above it), and a bowl released just clear of its fitted mug went 3-5 mm into
# the real one and was thrown off by the overlap (8 of 30 rendered procedural frames, bench/
# placement.py, SYNTHETIC). Placed of 30 rendered bowl-on-mug frames, procedural mugs + REAL
# mug meshes, by this clearance: 0 mm 22 + 26, 3 mm 28 + 25, 5 mm 29 + 25, 8 mm 28 + 29,
# 10 mm 29 + 30, 15 mm 28 + 29 (bottles in boxes 26 of 30 at 0, 5 and 10 mm). From clean
# clouds at 10 mm: bowls 100% upright and tilted (93 and 97% before), bottles 100% as before.
RELEASE_CLEARANCE_M = 0.01
# the longest move the contact is asked about: a refinement up to REFINE_MAX_M (the lift's
# search past it) and the release clearance on top
CONTACT_REACH_M = 1.5 * REFINE_MAX_M + RELEASE_CLEARANCE_M


@dataclass
class Placement:
    pose: np.ndarray  # (4, 4) the child's target pose (child -> frame)
    motion: np.ndarray  # (4, 4) target · current⁻¹, applied to the child as it is now
    pre_place: np.ndarray  # (4, 4) the child's pose where the last motion starts
    residual_m: float  # RMS of the transfer's Kabsch fit
    refined_m: float  # how far the refinement moved the child
    penetration_m: float  # the deepest overlap of the two fitted shapes at the target
    demonstration: str
    seconds: float  # the transfer
    refine_seconds: float  # the overlap check and refinement (0 without)


def _moved(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def _aligned(fit: ShapeFit, indices: np.ndarray, observed: np.ndarray | None) -> np.ndarray:
    """The fit's completed points, moved where its contact region meets the observed cloud."""
    if observed is None or len(observed) == 0:
        return fit.completed
    return _moved(fit.completed, align_region(fit.completed, indices, observed))


@dataclass
class RodAnchor:
    """A demonstration's contact carried to a rod seen in the frame (models/placing/rods)."""

    demo: PlaceDemonstration  # the demonstration's pairs on the rod only
    parent_points: np.ndarray  # (N, 3) the fitted parent's points, those pairs' carried
    rod: Rod  # the rod seen, in the frame
    move: np.ndarray  # (4, 4) the demonstrated rod's frame (parent frame) onto the seen rod's


def _on_seen_rod(
    demo: PlaceDemonstration,
    parent: ShapeFit,
    observed: np.ndarray | None,
    viewpoint: np.ndarray | None = None,
) -> RodAnchor | None:
    """Where the demonstration hangs the child on a rod (a tree's branch): its pairs on the rod
    carried to the rod seen in ``observed`` (the one pointing nearest where the fit puts the
    demonstrated rod); None where there is no rod to go by (no rod in the demonstration, no
    cloud, a parent not upright, no rod seen)."""
    demo_rod = demo.rod
    if demo_rod is None or observed is None or len(observed) == 0 or parent.mode != "upright":
        return None
    up = parent.pose[:3, 2] / np.linalg.norm(parent.pose[:3, 2])
    rods = find_rods(observed, up, viewpoint)
    seen = nearest_in_azimuth(rods, parent.pose[:3, :3] @ demo_rod.direction, up)
    keep = demo_rod.distance(demo.parent_points) < ON_ROD_M  # (P,)
    if seen is None or keep.sum() < 3:
        return None
    move = rod_move(demo.parent_points[keep], demo_rod, np.array([0.0, 0.0, 1.0]), seen, up)
    points = parent.completed.copy()
    points[demo.parent_indices[keep]] = _moved(demo.parent_points[keep], move)
    on_rod = replace(
        demo,
        child_neighbours=demo.child_neighbours[keep],
        child_offsets=demo.child_offsets[keep],
        parent_indices=demo.parent_indices[keep],
        parent_points=demo.parent_points[keep],
    )
    return RodAnchor(on_rod, points, seen, move)


def predict_placement(
    demo: PlaceDemonstration,
    child: ShapeFit,
    parent: ShapeFit,
    refine: bool = True,
    child_observed: np.ndarray | None = None,
    parent_observed: np.ndarray | None = None,
    viewpoint: np.ndarray | None = None,
) -> Placement:
    """Where ``child`` goes on ``parent`` (both fitted in one frame) by ``demo``; with the
    observed clouds (M, 3), each contact region is first aligned to what was seen of it (or,
    for a demonstration on a rod, carried to the rod seen in ``parent_observed``; ``viewpoint``
    (3,): the camera's position in their frame, for clouds seen from one side)."""
    t0 = time.perf_counter()
    anchor = _on_seen_rod(demo, parent, parent_observed, viewpoint)
    attitude = None
    if anchor is not None:
        demo, parent_points = anchor.demo, anchor.parent_points
        # hung as demonstrated against the rod: the attitude turns with the seen rod's rise
        # and heading, not only with the fitted tree's yaw
        attitude = anchor.move[:3, :3] @ demo.child_in_parent[:3, :3]
    else:
        parent_points = _aligned(parent, demo.parent_indices, parent_observed)
    child_points = _aligned(child, demo.child_neighbours, child_observed)
    pred = transfer_placement(
        demo,
        child_points,
        child.pose,
        parent_points,
        parent.pose,
        parent.mode == "upright",
        attitude,
    )
    seconds = time.perf_counter() - t0
    motion, pose, pre = pred.motion, pred.pose, pred.pre_place
    t1 = time.perf_counter()
    child_surface = Surface.from_mesh(_moved(child.vertices, motion), child.faces, REFINE_POINTS)
    parent_surface = Surface.from_mesh(parent.vertices, parent.faces, REFINE_POINTS)
    if refine and anchor is not None:
        offset = threading_offset(_moved(child.completed, motion), anchor.rod)
        if np.linalg.norm(offset) > REFINE_MAX_M:
            offset = np.zeros(3)
        # only the overlap where it was threaded is asked for (it is reported)
        contact = Contact(child_surface, parent_surface, reach_m=float(np.linalg.norm(offset)))
    elif refine:
        contact = Contact(child_surface, parent_surface, CONTACT_REACH_M, along=pred.axis)
        # a child put on the parent's axis is lifted out along it: moved across, it leaves the
        # axis it was put on (a bowl centred on a mug was pushed 5-20 mm sideways off the rim).
        # Searched past REFINE_MAX_M, so that a lift that does not clear is left undone below
        offset = contact.separate(along=pred.axis, longest_m=1.5 * REFINE_MAX_M)
        if np.linalg.norm(offset) > REFINE_MAX_M:
            offset = np.zeros(3)
        if pred.axis is not None:  # let go above the contact
            offset = offset + pred.axis / np.linalg.norm(pred.axis) * RELEASE_CLEARANCE_M
    else:
        offset = np.zeros(3)
        contact = Contact(child_surface, parent_surface, reach_m=0.0)
    shift = np.eye(4)
    shift[:3, 3] = offset
    return Placement(
        shift @ pose,
        shift @ motion,
        shift @ pre,
        pred.residual_m,
        float(np.linalg.norm(offset)),
        contact.penetration_m(offset),
        demo.name,
        seconds,
        time.perf_counter() - t1 if refine else 0.0,
    )
