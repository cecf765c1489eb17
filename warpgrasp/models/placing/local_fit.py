"""Local alignment of a fit where a placement touches: the part of the fitted shape near the
demonstration's contact points, moved rigidly onto the observed cloud by a few ICP steps.

A whole-object fit spends its points where the object's area is: a mug tree's base and post
hold 95% of its surface and its branch 5%, so the fitted tree's contact points sit 4.8 mm off
the real tree (median over 10 held-out procedural trees, full clouds; 3.4 mm after this), too
far for a handle with 3 mm to spare on each side. Where the contact region is in view, the
observed points there decide.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..boxes import bounds, inside

REGION_M = 0.02  # fitted points this close to a contact point make up the region
MATCH_M = 0.01  # observed points farther than this from the region are not its match
MIN_MATCHES = 30
REGION_POINTS = 400
ITERATIONS = 10  # ICP steps


def align_region(
    completed: np.ndarray, indices: np.ndarray, observed: np.ndarray, iterations: int = ITERATIONS
) -> np.ndarray:
    """The rigid transform (4, 4) that moves the fitted region around ``completed[indices]``
    onto ``observed`` (M, 3); the identity where too little of it is in view."""
    contact = completed[np.unique(indices)]
    # a rigid fit needs few points, and ICP's time is their count: every 4th point is enough
    # to find the region, and at most REGION_POINTS of it are moved
    candidates = completed[::4]
    # ... and of those only the ones in the contact's box grown by REGION_M can be that near:
    # the tree's bounded query then sees a contact's share of them (exact: the same region)
    lo, hi = bounds(contact)
    candidates = candidates.compress(inside(candidates, lo - REGION_M, hi + REGION_M), axis=0)
    d, _ = cKDTree(contact, balanced_tree=False, compact_nodes=False).query(
        candidates, distance_upper_bound=REGION_M
    )
    region = candidates[np.isfinite(d)]  # (R, 3)
    if len(region) > REGION_POINTS:
        region = region[np.linspace(0, len(region) - 1, REGION_POINTS).astype(int)]
    return icp(region, observed, iterations)


def icp(region: np.ndarray, observed: np.ndarray, iterations: int = ITERATIONS) -> np.ndarray:
    """Point-to-point ICP of ``region`` (R, 3) onto ``observed`` (M, 3): each step matches
    every region point to its nearest observed point within MATCH_M and moves the region by
    their Kabsch fit. The identity where fewer than MIN_MATCHES are matched at the start, or
    at the end (moved out of view).

    By open3d's ``registration_icp``: the same steps as the plain loop of scipy queries and
    Kabsch it replaces (the same transforms to 5e-15 on 69 regions of bench placements, clean
    and rendered), the whole alignment 2.05 against 3.32 ms a region (median, in one process,
    measured): ten steps of 400 nearest-neighbour queries were most of a placement's time."""
    import open3d as o3d  # lazily, as everywhere: its import is 0.6 s

    if len(observed) == 0 or len(region) < MIN_MATCHES:
        return np.eye(4)
    # matched at the start: the observed points in the region's box grown by MATCH_M are all
    # that can match (open3d's evaluate_registration counts the same, in twice the time)
    lo, hi = bounds(region)
    near = observed.compress(inside(observed, lo - MATCH_M, hi + MATCH_M), axis=0)
    if len(near) == 0:
        return np.eye(4)
    dist, _ = cKDTree(near, balanced_tree=False, compact_nodes=False).query(
        region, distance_upper_bound=MATCH_M
    )
    if np.isfinite(dist).sum() < MIN_MATCHES:
        return np.eye(4)  # out of view: nothing to align to
    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(region)))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(observed)))
    # no early stop on the fit's relative change (the loop it replaces ran all its steps)
    criteria = reg.ICPConvergenceCriteria(
        relative_fitness=0.0, relative_rmse=0.0, max_iteration=iterations
    )
    result = reg.registration_icp(
        source, target, MATCH_M, np.eye(4), reg.TransformationEstimationPointToPoint(), criteria
    )
    if len(result.correspondence_set) < MIN_MATCHES:
        return np.eye(4)
    return np.asarray(result.transformation)
