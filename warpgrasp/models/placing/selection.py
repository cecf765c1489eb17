"""Choosing between several placement demonstrations of one task (METHOD.md §3: the
self-prediction heuristic). Each demonstration is asked to predict every other one's outcome
from that one's own fitted objects; the demonstration whose predictions land closest to what
was demonstrated is kept. An odd demonstration (a child fitted badly, a placement another
demonstrator would not make) predicts the others badly and is passed over."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..shape.model import ShapeModel
from .demonstration import PlaceDemonstration, transfer_placement


def demonstrated_objects(
    demo: PlaceDemonstration, child: ShapeModel, parent: ShapeModel
) -> tuple[np.ndarray, np.ndarray]:
    """The demonstration's fitted child (N, 3) at its placement and parent (M, 3), in the
    parent's frame, rebuilt from the latents and scales it stores."""
    c = child.instance_points(_latent(demo.child_latent, child)) * demo.child_scale
    p = parent.instance_points(_latent(demo.parent_latent, parent)) * demo.parent_scale
    pose = demo.child_in_parent
    return c @ pose[:3, :3].T + pose[:3, 3], p


def _latent(latent: np.ndarray, model: ShapeModel) -> np.ndarray | None:
    """The stored latent, fitted to the model's length (None: the mean shape)."""
    if len(latent) == 0:
        return None
    out = np.zeros(model.num_components)
    n = min(len(latent), model.num_components)
    out[:n] = latent[:n]
    return out


def surface_gap_m(a: np.ndarray, b: np.ndarray) -> float:
    """The symmetric mean nearest-point distance (metres) between two clouds (N, 3), (M, 3):
    a bowl turned about its axis is where it was, which pointwise distances would deny."""
    da, _ = cKDTree(b).query(a, k=1)
    db, _ = cKDTree(a).query(b, k=1)
    return float((da.mean() + db.mean()) / 2.0)


def cross_prediction_errors(
    demos: list[PlaceDemonstration], child: ShapeModel, parent: ShapeModel
) -> np.ndarray:
    """(D,) for each demonstration, how far (metres, :func:`surface_gap_m`) it puts each other
    demonstration's child from where that child was demonstrated: the median over the others,
    so that one odd demonstration does not count against every good one; zeros for a single
    demonstration."""
    if len(demos) < 2:
        return np.zeros(len(demos))
    scenes = [demonstrated_objects(d, child, parent) for d in demos]
    errors = np.full((len(demos), len(demos)), np.nan)  # [source, target]
    for j, (d, (placed, parent_pts)) in enumerate(zip(demos, scenes, strict=True)):
        pose = d.child_in_parent
        for i, source in enumerate(demos):
            if i == j:
                continue
            # as /v1/place predicts for a parent standing upright
            moved = transfer_placement(source, placed, pose, parent_pts, np.eye(4), True).motion
            after = placed @ moved[:3, :3].T + moved[:3, 3]
            errors[i, j] = surface_gap_m(after, placed)
    return np.nanmedian(errors, axis=1)
