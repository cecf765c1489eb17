"""Rods sticking out of an upright parent (a mug tree's branches, a peg, a hook), found in its
observed cloud, and the carrying of a demonstration's contact from one rod to another.

Why: a mug hangs on a branch 8-10 mm thick with a few millimetres to spare inside its handle,
and the branches are where a whole-object fit is worst: they hold about 5% of a tree's surface,
the post is round (only the branches say where the tree points), and the learned tree model's
mean shape blurs its training trees' branches into one. On 20 held-out procedural trees (clean
full clouds, SYNTHETIC) the fitted trees' yaw was off by about 20 degrees on 3 of the first 10
(120 on one) and their contact points 3-10 mm off the true tree (median per trial), while the
branches found in the observed cloud as below came out with the right number and directions.
So the contact is carried by the rod that was seen: a frame at the rod's root plus the
demonstrated distance along it, x along the rod (a frame turned only about the vertical put
the carried handle hole 10-16 mm low: branches rise 15-45 degrees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..clustering import dbscan_labels

POST_BAND = (0.3, 0.6)  # of the height: where the post alone is seen (above the base, below rods)
ROD_CLEARANCE_M = 0.006  # points this far outside the post's radius may belong to a rod
ROD_LOWEST = 0.35  # of the height: rods start above this (a tree's base is wide, not a rod)
CLUSTER_EPS_M = 0.01  # DBSCAN neighbourhood: points of one rod are this close
MIN_ROD_POINTS = 25  # fewer points than this are a stray patch, not a rod
# shorter than this is a stub (the post's far side, a knot of edge pixels), not a rod to hang
# on: the stubs found on rendered trees were 8-19 mm, the procedural branches are 70-120 mm
MIN_ROD_LENGTH_M = 0.03
# 90% of a rod's points lie this close to its axis: 3.3-5.8 mm on rendered 8-10 mm branches,
# 37-41 mm for two branches clustered as one, 14 mm for a patch of edge pixels
MAX_ROD_SPREAD_M = 0.01
ROOT_SPLIT_M = 0.025  # two rods joined at the post part this far out
ON_ROD_M = 0.015  # a contact point this close to a rod's axis touches the rod


@dataclass(frozen=True)
class Rod:
    """A straight rod: its axis from where it leaves the post (``root``, (3,)) along
    ``direction`` (3,), unit, pointing away from the post, for ``length_m``."""

    root: np.ndarray
    direction: np.ndarray
    length_m: float
    radius_m: float = 0.0  # 90% of its points lie this close to the axis (0: not measured)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of points (P, 3) to the rod's axis line (P,): what of each point's offset
        from the root is not along the rod (Pythagoras, in 0.2 of the 0.55 ms the cross
        product's norm took on a mug's 11,000 points; equal to 2e-16 m)."""
        rel = np.asarray(points, np.float64) - self.root  # (P, 3)
        along = rel @ self.direction
        return np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0))

    def along(self, points: np.ndarray) -> np.ndarray:
        """How far along the rod from its root points (P, 3) project (P,)."""
        return (points - self.root) @ self.direction

    def frame(self, s: float, up: np.ndarray) -> np.ndarray:
        """A frame (4, 4) at ``s`` metres along the rod: x along it, y level (up × x)."""
        x = self.direction
        y = np.cross(up, x)
        y /= np.linalg.norm(y)
        out = np.eye(4)
        out[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
        out[:3, 3] = self.root + s * x
        return out

    def moved(self, transform: np.ndarray) -> Rod:
        return Rod(
            transform[:3, :3] @ self.root + transform[:3, 3],
            transform[:3, :3] @ self.direction,
            self.length_m,
            self.radius_m,
        )

    def as_array(self) -> np.ndarray:
        """(2, 3): the root and the direction (the demonstration file's form; length unused)."""
        return np.stack([self.root, self.direction])


def _level(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The part of vectors (..., 3) across ``up``."""
    return v - (v @ up)[..., None] * up


def post_axis(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """The upright post of a cloud (N, 3): a point on its axis (3,), its radius, the cloud's
    bottom and height along ``up``; the post is the middle band of the height, where only it
    is seen."""
    h = points @ up
    bottom, top = np.percentile(h, [1, 99])
    height = float(top - bottom)
    band = points[(h > bottom + POST_BAND[0] * height) & (h < bottom + POST_BAND[1] * height)]
    if len(band) == 0:
        band = points
    flat = _level(band, up)
    centre = np.median(flat, axis=0)
    radius = float(np.median(np.linalg.norm(flat - centre, axis=1)))
    return centre, radius, float(bottom), height


def find_rods(points: np.ndarray, up: np.ndarray, viewpoint: np.ndarray | None = None) -> list[Rod]:
    """The rods of an upright object's cloud (N, 3), ``up`` its vertical: clusters of the
    points off the post above ROD_LOWEST of the height, each a line by PCA. ``viewpoint``
    (3,): where the camera that saw the cloud was, for a cloud seen from one side (see
    ``axis_behind``); None for a cloud of the whole surface."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    points = np.asarray(points, np.float64)
    if len(points) < MIN_ROD_POINTS:
        return []
    centre, radius, bottom, height = post_axis(points, up)
    off = np.linalg.norm(_level(points, up) - centre, axis=1)  # (N,) from the post's axis
    high = points @ up > bottom + ROD_LOWEST * height
    rods = _rods_in(
        points[(off > radius + ROD_CLEARANCE_M) & high], centre, radius, up, True, viewpoint
    )
    # a rod longer than the object is tall is no branch of it: a line through stray points
    # far off (a 1.2-1.5 m "rod" through the background pixels a rendered tree's mask held)
    return [rod for rod in rods if rod.length_m <= height]


def _rods_in(
    candidates: np.ndarray,
    centre: np.ndarray,
    radius: float,
    up: np.ndarray,
    split: bool,
    viewpoint: np.ndarray | None = None,
) -> list[Rod]:
    """Rods among candidate points (C, 3). A cluster too thick for a rod is two rods joined
    at the post (both leave it at one height): with ``split``, it is clustered again without
    its points within ROOT_SPLIT_M of the post."""
    if len(candidates) < MIN_ROD_POINTS:
        return []
    labels = dbscan_labels(candidates, CLUSTER_EPS_M, 5)
    rods = []
    for k in sorted(set(labels) - {-1}):
        cluster = candidates[labels == k]  # (C, 3)
        if len(cluster) < MIN_ROD_POINTS:
            continue
        mean = cluster.mean(0)
        direction = np.linalg.svd(cluster - mean, full_matrices=False)[2][0]
        rod = rod_from_line(mean, direction, centre, up)
        spread = float(np.percentile(rod.distance(cluster), 90))
        if spread > MAX_ROD_SPREAD_M:
            if split:
                off = np.linalg.norm(_level(cluster, up) - centre, axis=1)
                far = cluster[off > radius + ROOT_SPLIT_M]
                rods += _rods_in(far, centre, radius, up, False, viewpoint)
            continue
        if viewpoint is not None:  # the axis behind what was seen (its spread as measured)
            rod = rod_from_line(
                axis_behind(cluster, mean, rod.direction, viewpoint), rod.direction, centre, up
            )
        length = float(rod.along(cluster).max())
        if length >= MIN_ROD_LENGTH_M:
            rods.append(Rod(rod.root, rod.direction, length, spread))
    return rods


def axis_behind(
    cluster: np.ndarray, mean: np.ndarray, direction: np.ndarray, viewpoint: np.ndarray
) -> np.ndarray:
    """A point (3,) on the axis of a round rod whose points ``cluster`` (C, 3) (their mean
    ``mean``, the rod along ``direction``) a camera at ``viewpoint`` saw. Why: a camera sees a
    rod's near half only, and the line through those points runs in front of the axis,
    towards the camera (3.3-4.5 mm on rendered branches of 3.7-7.5 mm radius, SYNTHETIC): the
    threading then puts the handle's hole that much off the real rod. The near half of a
    circle of radius r, sampled evenly across (as pixels sample it), has its mean pi/4 r in
    front of the centre; r is half the points' width across the rod."""
    look = mean - np.asarray(viewpoint, np.float64)
    across = np.cross(direction, look)
    if np.linalg.norm(across) < 1e-9:
        return mean  # looking along the rod: no cross-section to read
    across /= np.linalg.norm(across)
    away = np.cross(across, direction)
    if away @ look < 0:
        away = -away
    width = np.percentile((cluster - mean) @ across, [5, 95])
    r = min(float(width[1] - width[0]) / 2, MAX_ROD_SPREAD_M)
    return mean + np.pi / 4 * r * away


def rod_from_line(
    point: np.ndarray, direction: np.ndarray, post: np.ndarray, up: np.ndarray
) -> Rod:
    """The rod along the line through ``point`` (3,) with ``direction`` (3,), turned to point
    away from the post whose axis passes through ``post`` (3,) along ``up``, rooted where the
    line passes nearest that axis (horizontally)."""
    direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    out = _level(np.asarray(point, np.float64) - post, up)
    if direction @ out < 0:
        direction = -direction
    level_dir = _level(direction, up)
    t = -float(out @ level_dir) / max(float(level_dir @ level_dir), 1e-12)
    return Rod(point + t * direction, direction, 0.0)


def rod_touched(rods: list[Rod], contact: np.ndarray, least: int = 5) -> Rod | None:
    """Of ``rods``, the one most contact points (P, 3) lie on (within ON_ROD_M of its axis,
    between its root and its tip), if at least ``least`` do."""

    def on(rod: Rod) -> int:
        along = rod.along(contact)
        near = (
            (rod.distance(contact) < ON_ROD_M) & (along >= 0) & (along <= rod.length_m + ON_ROD_M)
        )
        return int(near.sum())

    counts = [on(rod) for rod in rods]
    if not counts or max(counts) < least:
        return None
    return rods[int(np.argmax(counts))]


def nearest_in_azimuth(rods: list[Rod], direction: np.ndarray, up: np.ndarray) -> Rod | None:
    """The rod pointing nearest ``direction`` (3,) about the vertical."""
    if not rods:
        return None
    want = _level(np.asarray(direction, np.float64), up)

    def turn(rod: Rod) -> float:
        have = _level(rod.direction, up)
        return float(np.arctan2(np.cross(want, have) @ up, want @ have))

    return min(rods, key=lambda rod: abs(turn(rod)))


def rod_move(
    contact: np.ndarray, demo_rod: Rod, demo_up: np.ndarray, seen_rod: Rod, seen_up: np.ndarray
) -> np.ndarray:
    """The rigid move (4, 4) that carries what touches ``demo_rod`` (contact points (P, 3))
    to the same place on ``seen_rod``: the frame at the demonstrated distance along the rod
    (the median of the contact points on it) onto the frame at that distance along the seen
    rod (short of its tip by a centimetre)."""
    on = demo_rod.distance(contact) < ON_ROD_M
    s = float(np.median(demo_rod.along(contact[on]))) if on.sum() >= 5 else 0.0
    s = max(s, 0.0)
    s_seen = min(s, max(0.0, seen_rod.length_m - 0.01))
    return seen_rod.frame(s_seen, seen_up) @ np.linalg.inv(demo_rod.frame(s, demo_up))


HOLE_NEAR_M = 0.04  # the child's points this close to the rod's axis may ring it
HOLE_SLAB_M = 0.02  # ... and this far along the rod from where they ring it
CLEARANCE_M = 0.002  # room left around the rod
# the rod is inside a ring that has points in every one of these directions: the octants,
# as threading_offset tests them (a bit per octant)
SECTORS = 8
THREAD_REACH_M = 0.02
RING_CELL_M = 0.002
# of two shifts that leave the rod threaded, the one with more room wins, less 5% of the
# extra shift (room is a clearance in metres; the term only breaks near-ties)
SHIFT_COST = 0.05


def threading_offset(
    points: np.ndarray, rod: Rod, reach_m: float = THREAD_REACH_M, step_m: float = 0.001
) -> np.ndarray:
    """The least shift (3,) across ``rod``, at most ``reach_m``, that leaves the rod threaded
    through the child (N, 3; its fitted surface at the placement: a handle's points ring the
    rod) with room for it (no point of the child within the rod's radius and CLEARANCE_M of
    the axis, along the rod's length). Zero where no shift within reach does.

    Why: a mug hangs on a branch 8-10 mm thick through a handle hole 11-30 mm wide, and the
    transfer leaves the hole 5-17 mm beside the branch (20 clean procedural trials, SYNTHETIC)
    while the branch seen is within 2.5 mm of the true one: the seen rod decides."""
    along, dist = rod.along(points), rod.distance(points)  # (N,), (N,)
    by_rod = (along >= 0) & (along <= rod.length_m) & (dist < HOLE_NEAR_M)  # where the rod is
    near, a = points[by_rod], along[by_rod]
    if len(near) < SECTORS:
        return np.zeros(3)
    close = dist[by_rod] < HOLE_NEAR_M / 2
    centre = float(np.median(a[close])) if close.any() else float(np.median(a))
    ring = near[np.abs(a - centre) < HOLE_SLAB_M]
    e1 = np.cross(rod.direction, [0.0, 0.0, 1.0])  # a basis across the rod
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(rod.direction, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(rod.direction, e1)

    def across(p: np.ndarray) -> np.ndarray:  # (P, 3) -> (P, 2)
        rel = p - rod.root
        return np.stack([rel @ e1, rel @ e2], axis=1)

    steps = np.arange(-reach_m, reach_m + step_m / 2, step_m)
    grid = np.stack(np.meshgrid(steps, steps), -1).reshape(-1, 2)  # (G, 2) axis positions
    grid = grid[np.linalg.norm(grid, axis=1) <= reach_m + 1e-9]
    # the room at each position: its distance to the nearest child point across the rod, by a
    # tree (every position against every point was most of a mug's placement: 0.3 s); the
    # ring is then judged only where there is room
    room = cKDTree(across(near), balanced_tree=False, compact_nodes=False).query(grid)[0]  # (G,)
    roomy = np.flatnonzero(room >= rod.radius_m + CLEARANCE_M)
    # the ring's points one per RING_CELL_M square across the rod: whether a sector holds a
    # point within reach does not need the fit's density (about 1,800 points ring a mug's
    # handle and body; every roomy position against each of them was most of the time)
    flat = across(ring)  # (R, 2)
    cell = np.floor(flat / RING_CELL_M).astype(np.int64)
    flat = flat[np.unique(cell[:, 0] * 100_003 + cell[:, 1], return_index=True)[1]]  # (R', 2)
    dx = (flat[None, :, 0] - grid[roomy, None, 0]).astype(np.float32)  # (G', R')
    dy = (flat[None, :, 1] - grid[roomy, None, 1]).astype(np.float32)
    within = dx * dx + dy * dy < HOLE_NEAR_M**2
    # the octant of each direction (eight 45-degree sectors) by signs and which of |dx|, |dy|
    # is larger, as a bit per sector: a position is ringed where its bits cover all eight
    steep = np.abs(dy) > np.abs(dx)
    octant = (dy >= 0).astype(np.uint8) * 4 + np.where(
        dy >= 0, (dx < 0) * 2 + (steep == (dx >= 0)), (dx >= 0) * 2 + (steep == (dx < 0))
    ).astype(np.uint8)
    bits = np.where(within, np.left_shift(np.uint8(1), octant), np.uint8(0))
    ringed = np.bitwise_or.reduce(bits, axis=1) == (1 << SECTORS) - 1  # (G',) all eight
    ok = np.zeros(len(grid), bool)
    ok[roomy] = ringed  # a child point within reach in every direction
    if not ok.any():
        return np.zeros(3)
    # the most room, not the least shift: the fitted handle is a few millimetres off the real
    # one, and a rod put just clear of the fitted handle went through the real one
    shift = np.linalg.norm(grid[ok], axis=1)
    best = grid[ok][int(np.argmax(room[ok] - SHIFT_COST * shift))]
    return -(best[0] * e1 + best[1] * e2)  # the child moves, not the rod: the other way
