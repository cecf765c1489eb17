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
from ..grasping.kabsch import kabsch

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
    # only what could have been seen: observed points near the region
    tree = cKDTree(observed, balanced_tree=False, compact_nodes=False)  # built in half the time
    total = np.eye(4)
    moved = region
    for _ in range(iterations):
        dist, idx = tree.query(moved, distance_upper_bound=MATCH_M)
        ok = np.isfinite(dist)
        if ok.sum() < MIN_MATCHES:
            break  # out of view (or moved out of it): keep what was found so far
        step = kabsch(moved[ok], observed[idx[ok]])
        moved = moved @ step[:3, :3].T + step[:3, 3]
        total = step @ total
        if np.linalg.norm(step[:3, 3]) < 1e-5:
            break
    return total
