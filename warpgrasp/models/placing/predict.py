"""A placement from two fitted objects: the demonstration's transfer (interaction warping),
then the smallest translation that takes the child out of the parent where the warped shapes
overlap (the original stops after the transfer)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..shape.inference import ShapeFit
from .contact import Contact, Surface
from .demonstration import PlaceDemonstration, transfer_placement
from .local_fit import align_region

REFINE_POINTS = 6000  # surface points per object for the refinement (about 3 mm apart on a tree)
# A refinement is a small correction: one that must move the child further than this to clear
# the overlap is not kept (the two fits disagree more than a nudge can mend; the transfer stands
# and its overlap is reported)
REFINE_MAX_M = 0.02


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


def predict_placement(
    demo: PlaceDemonstration,
    child: ShapeFit,
    parent: ShapeFit,
    refine: bool = True,
    child_observed: np.ndarray | None = None,
    parent_observed: np.ndarray | None = None,
) -> Placement:
    """Where ``child`` goes on ``parent`` (both fitted in one frame) by ``demo``; with the
    observed clouds (M, 3), each contact region is first aligned to what was seen of it."""
    t0 = time.perf_counter()
    child_points = _aligned(child, demo.child_neighbours, child_observed)
    parent_points = _aligned(parent, demo.parent_indices, parent_observed)
    pred = transfer_placement(
        demo, child_points, child.pose, parent_points, parent.pose, parent.mode == "upright"
    )
    seconds = time.perf_counter() - t0
    motion, pose, pre = pred.motion, pred.pose, pred.pre_place
    t1 = time.perf_counter()
    contact = Contact(
        Surface.from_mesh(_moved(child.vertices, motion), child.faces, REFINE_POINTS),
        Surface.from_mesh(parent.vertices, parent.faces, REFINE_POINTS),
    )
    offset = contact.separate() if refine else np.zeros(3)
    if np.linalg.norm(offset) > REFINE_MAX_M:
        offset = np.zeros(3)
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
