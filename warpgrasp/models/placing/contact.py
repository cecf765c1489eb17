"""Contact between two fitted objects: which points of one lie inside the other, and the
smallest translation that takes the child out of the parent (the original method has no such
check: a predicted mug can end up with the branch through its wall).

Depth is read off the nearest surface points and their outward normals, both ways (child points
in the parent, parent points in the child), on points sampled on the fits' warped meshes with
their faces' normals. Dense enough samples tell the two sides of a 2 mm wall apart; the
placement models' walls are 2-8 mm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..boxes import bounds, inside

TOLERANCE_M = 0.001  # depth below this is contact, not interpenetration
NEAR_SURFACE_M = 0.005  # depth is read only this close to the other's surface (walls are 2-8 mm)
NEIGHBOURS = 8  # nearest surface points whose tangent planes are tried
EDGE_SLACK_M = 0.003  # ... those at most this much farther than the nearest
# a lift out of an overlap is found to this: a placement lets the child go 10 mm above it in
# any case (placing/predict.RELEASE_CLEARANCE_M), and each halving is a check of the overlap
LIFT_TOLERANCE_M = 0.0005
POINTS = 20000  # surface points per object: about 2 mm apart on a 30 cm box


@dataclass(frozen=True)
class Surface:
    """An object's surface as points (N, 3) with outward normals (N, 3), in one frame."""

    points: np.ndarray
    normals: np.ndarray

    @classmethod
    def from_mesh(
        cls, vertices: np.ndarray, faces: np.ndarray, count: int = POINTS, seed: int = 0
    ) -> Surface:
        """``count`` points sampled evenly on a mesh, each with its face's normal (a fitted
        instance's warped mesh: the normals follow the warp).

        The same draw as ``trimesh.sample.sample_surface(mesh, count, seed=seed)`` (faces by
        area, then a point in each by two uniforms, folded into the triangle), done here on
        the arrays: building a Trimesh and its caches for it was 1 ms of the 2.7 a placement's
        sampling took (measured; the points and normals agree to 1e-16)."""
        # column by column, as 1-D arrays: the (N, 3) forms' broadcasts ran a three-long inner
        # loop per row (0.9 against 1.4 ms for 6,000 points; the same bits)
        v, f = np.asarray(vertices, np.float64), np.asarray(faces)
        corner = [[v[f[:, j], i] for i in range(3)] for j in range(3)]  # [corner][axis]: (F,)
        e0 = [corner[1][i] - corner[0][i] for i in range(3)]  # the two edges from corner 0
        e1 = [corner[2][i] - corner[0][i] for i in range(3)]
        cross = np.stack(
            [
                e0[(i + 1) % 3] * e1[(i + 2) % 3] - e0[(i + 2) % 3] * e1[(i + 1) % 3]
                for i in range(3)
            ],
            axis=1,
        )  # (F, 3)
        area = np.linalg.norm(cross, axis=1)  # (F,) twice the area: only ratios matter
        rng = np.random.default_rng(seed)
        cumulative = np.cumsum(area)
        face = _bins(cumulative, rng.random(count) * cumulative[-1])  # (count,)
        uv = rng.random((count, 2))
        outside = uv[:, 0] + uv[:, 1] > 1.0
        uv[outside] = 1.0 - uv[outside]  # the far half of the square folded onto the triangle
        u, w = uv[:, 0], uv[:, 1]
        points = np.stack(
            [corner[0][i][face] + (u * e0[i][face] + w * e1[i][face]) for i in range(3)], axis=1
        )
        normals = (cross / np.maximum(area, 1e-300)[:, None])[face]
        return cls(points, normals)

    def within(self, lo: np.ndarray, hi: np.ndarray) -> Surface:
        """The points inside the box [lo, hi] (3,), with their normals."""
        keep = inside(self.points, lo, hi)
        return Surface(self.points.compress(keep, axis=0), self.normals.compress(keep, axis=0))

    def thinned(self, count: int = POINTS) -> Surface:
        if len(self.points) <= count:
            return self
        pick = np.linspace(0, len(self.points) - 1, count).astype(int)
        return Surface(self.points[pick], self.normals[pick])


def _bins(edges: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``np.searchsorted(edges, values)``, searched in sorted order: the same indices in half
    the time, the sort included (0.26 against 0.52 ms for 6,000 values in 2,000 bins,
    measured)."""
    order = np.argsort(values)
    out = np.empty(len(values), np.intp)
    out[order] = np.searchsorted(edges, values[order])
    return out


class _NearCells:
    """Which points (P, 3) may lie within NEAR_SURFACE_M of a surface's points: the cells of
    that size the surface occupies, and their neighbours. Exact as a first cut (a point that
    near is at most one cell away from the cell of its nearest surface point along each axis)
    and a lookup per point, where the tree's bounded query it spares cost 0.5 us a point:
    the points of a placement near the other object are a few percent of them."""

    def __init__(self, points: np.ndarray):
        self.shape: tuple[int, ...] = (1, 1, 1)
        if len(points) == 0:  # nothing is near an empty surface
            self.low, self.mask = np.zeros(3), np.zeros(1, bool)
            return
        self.low = bounds(points)[0]
        cells = self._cells(points)
        occupied = np.zeros(tuple(int(c.max()) + 3 for c in cells), bool)
        occupied[tuple(cells)] = True
        self.mask = _dilated(occupied).ravel()
        self.shape = occupied.shape

    def _cells(self, points: np.ndarray) -> list[np.ndarray]:
        """Each point's cell, axis by axis (3 x (P,)): as 1-D arrays, not an (P, 3) one (see
        models/boxes). Two cells of margin below (the dilation's, and a border that stays
        empty, onto which points outside the grid are clipped: a lookup with no bounds
        test), and above."""
        return [
            np.floor((points[:, i] - self.low[i]) / NEAR_SURFACE_M).astype(np.int64) + 2
            for i in range(3)
        ]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Indices of the points that may be near (the rest are not)."""
        x, y, z = (
            np.clip(c, 0, n - 1) for c, n in zip(self._cells(points), self.shape, strict=True)
        )
        return np.flatnonzero(self.mask[(x * self.shape[1] + y) * self.shape[2] + z])


def _dilated(grid: np.ndarray) -> np.ndarray:
    """``grid`` (X, Y, Z) bool dilated by its 26 neighbours, one axis at a time: the 3x3x3 cube
    is three segments' sum, so three shifted ORs give scipy's ``binary_dilation`` with that
    cube exactly, in a tenth of its time (0.38 against 4.27 ms on a box's 62x64x43 grid,
    measured: the dilation was a fifth of a placement's refinement)."""
    out = grid.copy()
    for axis in range(3):
        step = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        step[tuple(hi)] |= out[tuple(lo)]
        step[tuple(lo)] |= out[tuple(hi)]
        out = step
    return out


def _depths(
    points: np.ndarray, surface: Surface, tree: cKDTree, cells: _NearCells
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of points (P, 3) to a surface (negative inside) and the normals there.

    Inside where the point lies behind the tangent plane of every one of its K nearest surface
    points that is within EDGE_SLACK_M of the nearest: the nearest point alone misjudges points
    off a rim or an edge (in front of one face, behind the other), and over a wall thinner than
    the samples' spacing (a 1.5 mm tray floor) the far side's samples are about as near as the
    near side's. The depth is the nearest of those planes. Conservative where faces meet in a
    concave edge (a handle on a body): an overlap there may be missed. Points farther than
    NEAR_SURFACE_M from the surface count as outside (distance inf, normal zero); ``cells``:
    the surface's, for the first cut."""
    signed = np.full(len(points), np.inf)
    out_normals = np.zeros_like(points)
    near = cells(points)
    # ... and of those, only the points within NEAR_SURFACE_M of the surface are judged. One
    # query bounded at NEAR_SURFACE_M + EDGE_SLACK_M finds them and their voting neighbours
    # at once: a neighbour past that bound could not vote for a point that near (the same
    # answers as an unbounded query after a bounded one, in 83% of their time, measured)
    bound = NEAR_SURFACE_M + EDGE_SLACK_M
    dist, idx = tree.query(points[near], k=NEIGHBOURS, distance_upper_bound=bound)
    keep = dist[:, 0] <= NEAR_SURFACE_M
    near, dist = near[keep], dist[keep]  # (M,), (M, K); inf where fewer than K are in bound
    idx = np.minimum(idx[keep], len(surface.points) - 1)  # those (index N) never vote
    if len(near) == 0:
        return signed, out_normals
    normals = surface.normals[idx]  # (M, K, 3)
    dots = np.einsum("mkj,mkj->mk", points[near, None, :] - surface.points[idx], normals)
    voting = dist <= dist[:, :1] + EDGE_SLACK_M  # (M, K); the nearest always votes
    inside = ((dots < 0) | ~voting).all(axis=1) & (dist[:, 0] <= NEAR_SURFACE_M)
    depth = np.where(voting, np.abs(dots), np.inf)
    best = np.argmin(depth, axis=1)  # (M,)
    rows = np.arange(len(near))
    signed[near] = np.where(
        inside, -depth[rows, best], np.where(dist[:, 0] <= NEAR_SURFACE_M, dist[:, 0], np.inf)
    )
    out_normals[near] = normals[rows, best]
    return signed, out_normals


class Contact:
    """Two surfaces, the child's free to translate: trees built once, queried at any offset
    (a parent point seen from the child moved by t is the point minus t seen from the child).

    With ``reach_m``, only offsets at most that long are asked for, and each surface keeps only
    its points inside the other's bounding box grown by the reach and the depth's own reach
    (NEAR_SURFACE_M + EDGE_SLACK_M): exact, as a point outside it is never within
    NEAR_SURFACE_M of the other surface nor among a judged point's neighbours there, and the
    trees and cells are built on the part where the objects meet (a mug on its tree: 27% of
    the tree's points, its branch and upper post; a bowl on a mug: 57-65% of each, measured).
    With ``along`` (3,) as well, only offsets along that direction, from 0 to the reach, are
    asked for (a lift out along an axis), and the boxes grow along it alone, on the side it
    sweeps: a bowl lifted off its mug keeps 20-30% of what the reach all round kept, a bottle
    lifted out of its box 2-60% of the box (measured on the bench's clean trials)."""

    def __init__(
        self,
        child: Surface,
        parent: Surface,
        reach_m: float | None = None,
        along: np.ndarray | None = None,
    ):
        child, parent = child.thinned(), parent.thinned()
        self.reach_m = reach_m
        self.along = (
            None if along is None else np.asarray(along, np.float64) / np.linalg.norm(along)
        )
        if reach_m is not None and len(child.points) and len(parent.points):
            near = NEAR_SURFACE_M + EDGE_SLACK_M
            if self.along is None:
                ahead = behind = np.full(3, reach_m)  # (3,) any way, as far as the reach
            else:  # the child moves by d * along, d in [0, reach]: per axis, one side only
                sweep = self.along * reach_m
                ahead, behind = np.maximum(sweep, 0.0), np.maximum(-sweep, 0.0)
            (clo, chi), (plo, phi) = bounds(child.points), bounds(parent.points)
            # a child point p is near the parent at some offset t when p + t is in the parent's
            # box (grown by near): p in that box less the sweep; a parent point, in the
            # child's box plus it
            child, parent = (
                child.within(plo - near - ahead, phi + near + behind),
                parent.within(clo - near - behind, chi + near + ahead),
            )
        if len(child.points) == 0 or len(parent.points) == 0:  # too far apart to meet
            child = parent = Surface(np.zeros((0, 3)), np.zeros((0, 3)))
        self.child, self.parent = child, parent
        # unbalanced and not compacted: built in half the time (0.8 against 1.6 ms for 6,000
        # points, measured), queried as fast, the same answers
        self._child_tree, self._parent_tree = (
            cKDTree(s.points, balanced_tree=False, compact_nodes=False)
            for s in (self.child, self.parent)
        )
        self._child_cells, self._parent_cells = (
            _NearCells(self.child.points),
            _NearCells(self.parent.points),
        )
        self._penetration: dict[bytes, float] = {}  # by offset: a search asks some twice

    def _within_reach(
        self, offset: np.ndarray, beyond: float = 0.0, direction: np.ndarray | None = None
    ) -> None:
        """Refuse an offset (3,), or a sweep ``beyond`` metres on from it along ``direction``,
        that this contact's points do not cover."""
        if self.reach_m is not None and np.linalg.norm(offset) + beyond > self.reach_m + 1e-9:
            raise ValueError(
                f"offset {np.linalg.norm(offset) + beyond:.4f} m is past this contact's reach "
                f"({self.reach_m} m): build it with a longer reach_m"
            )
        if self.along is not None:
            across = offset - (offset @ self.along) * self.along
            turned = direction is not None and beyond > 0 and direction @ self.along < 1 - 1e-9
            if np.linalg.norm(across) > 1e-9 or offset @ self.along < -1e-9 or turned:
                raise ValueError(
                    "this contact was built for offsets along "
                    f"{np.round(self.along, 4).tolist()} only: build it without along"
                )

    def depths(self, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances of the moved child's points in the parent (C,) and of the parent's
        points in the moved child (P,), with the normals there (C, 3), (P, 3)."""
        self._within_reach(offset)
        return self._depths_of(offset, slice(None), slice(None))

    def penetration_m(self, offset: np.ndarray | None = None) -> float:
        """The deepest interpenetration at ``offset`` (3,), metres; 0 where they only touch."""
        offset = np.zeros(3) if offset is None else np.asarray(offset, np.float64)
        self._within_reach(offset)
        key = offset.tobytes()
        if key not in self._penetration:
            # judged on the points in reach of the other's box alone: the same answer
            self._penetration[key] = self._penetration_of(offset, *self._in_reach(offset, 0.0))
        return self._penetration[key]

    def _in_reach(self, offset: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The child's points (at ``offset``) and the parent's that may come within
        NEAR_SURFACE_M of the other's surface when the child moves at most ``reach`` from
        ``offset``: those inside the other's bounding box grown by both. Only they can
        interpenetrate anywhere along a sweep, so the sweep's many depth checks look at them
        alone, exactly (a bowl's rim far out over its mug is never near it)."""
        grow = NEAR_SURFACE_M + reach
        child = self.child.points + offset
        parent = self.parent.points
        if len(child) == 0:  # too far apart to meet (and so both empty)
            return np.zeros(0, np.intp), np.zeros(0, np.intp)
        lo, hi = bounds(parent)
        near_child = np.flatnonzero(inside(child, lo - grow, hi + grow))
        lo, hi = bounds(child)
        near_parent = np.flatnonzero(inside(parent, lo - grow, hi + grow))
        return near_child, near_parent

    def _depths_of(
        self, offset: np.ndarray, child: np.ndarray | slice, parent: np.ndarray | slice
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``depths(offset)`` of the child's points ``child`` and the parent's ``parent``
        (indices) alone."""
        d1, n1 = _depths(
            self.child.points[child] + offset, self.parent, self._parent_tree, self._parent_cells
        )
        d2, n2 = _depths(
            self.parent.points[parent] - offset, self.child, self._child_tree, self._child_cells
        )
        return d1, n1, d2, n2

    def _penetration_of(
        self, offset: np.ndarray, child: np.ndarray | slice, parent: np.ndarray | slice
    ) -> float:
        """``penetration_m(offset)`` judged on the child's points ``child`` and the parent's
        ``parent`` (indices) alone."""
        d1, _, d2, _ = self._depths_of(offset, child, parent)
        return _deepest(d1, d2)

    def separate(
        self, iterations: int = 4, along: np.ndarray | None = None, longest_m: float = 0.02
    ) -> np.ndarray:
        """A short translation (3,) of the child that leaves no interpenetration deeper than
        TOLERANCE_M: the direction from Gauss-Newton on the linearised depths, the length the
        least along it that clears them (the full Gauss-Newton steps overshot twofold on a
        resized bowl on a mug: 10.5 mm for a 4.6 mm overlap). With ``along`` (3,), only along
        that direction, at most ``longest_m`` (then that length: not cleared)."""
        if along is not None:
            up = np.asarray(along, np.float64) / np.linalg.norm(along)
            return up * self._clearing(np.zeros(3), up, longest_m)
        offset = np.zeros(3)
        for _ in range(iterations):
            d1, n1, d2, n2 = self.depths(offset)
            # a move t changes d1 by +t·n1 and d2 by -t·n2: rows of J t = -d for the inside points
            in1, in2 = d1 < -TOLERANCE_M, d2 < -TOLERANCE_M
            if not (in1.any() or in2.any()):
                break
            rows = np.vstack([n1[in1], -n2[in2]])  # (M, 3)
            depth = np.concatenate([d1[in1], d2[in2]])  # (M,)
            step = np.linalg.solve(rows.T @ rows + 1e-6 * np.eye(3), -rows.T @ depth)
            length = float(np.linalg.norm(step))
            longest = 1.5 * length
            if self.reach_m is not None:  # no further from where it started than the reach
                longest = min(longest, self.reach_m - float(np.linalg.norm(offset)))
            if length < 1e-5 or longest < 1e-5:
                break
            offset = offset + step / length * self._clearing(offset, step / length, longest)
        return offset

    def _clearing(self, offset: np.ndarray, direction: np.ndarray, longest: float) -> float:
        """The least distance along ``direction`` (3,), unit, from ``offset`` that clears the
        overlap, to LIFT_TOLERANCE_M (``longest`` when none up to it does).

        Searched from where the depths at ``offset``, linearised, say the overlap clears (each
        point inside needs its depth over its normal's share of the direction): bisecting all
        of ``longest`` took eight overlap checks; from the guess, the two sunk bowls of the
        bench's first clean trials took 6 and 7, two sunk bottles 5 and 11 (a guess short)."""
        self._within_reach(offset, longest, direction)
        sweep = self._in_reach(offset, longest)

        def clear(d: float) -> bool:
            return self._penetration_of(offset + direction * d, *sweep) <= TOLERANCE_M

        d1, n1, d2, n2 = self._depths_of(offset, *sweep)
        # most transfers leave nothing to clear (11 of the 16 along the axis in the bench's
        # first clean trials, SYNTHETIC): one check then
        if _deepest(d1, d2) <= TOLERANCE_M:
            return 0.0
        # a move t along the direction changes d1 by t n1·dir and d2 by -t n2·dir; points whose
        # normal is nearly across the direction are not cleared by it (left to the search)
        rates = np.concatenate([n1 @ direction, -(n2 @ direction)])  # (C + P,)
        depths = np.concatenate([d1, d2])
        lifting = (depths < -TOLERANCE_M) & (rates > 0.2)
        guess = float(((-TOLERANCE_M - depths[lifting]) / rates[lifting]).max(initial=0.0))
        lo, hi = 0.0, min(longest, 1.25 * guess + LIFT_TOLERANCE_M)
        if not clear(hi):  # short of the guess (a sliver's depth says little): doubled
            if hi >= longest or not clear(longest):
                return longest
            while not clear(hi):
                lo, hi = hi, min(longest, 2.0 * hi)
        return _bisect(clear, lo, hi, LIFT_TOLERANCE_M)[1]

    def travel_until_contact(
        self, direction: np.ndarray, travel_m: float = 0.3, step_m: float = 0.004
    ) -> float:
        """How far the child can move along ``direction`` before it interpenetrates the parent
        (it then rests on it), to 0.25 mm; ``travel_m`` when nothing is in the way."""
        direction = np.asarray(direction, np.float64) / np.linalg.norm(direction)
        blocked = lambda d: self.penetration_m(direction * d) > TOLERANCE_M  # noqa: E731
        free = 0.0
        while free + step_m <= travel_m and not blocked(free + step_m):
            free += step_m
        if free + step_m > travel_m:
            return travel_m
        return _bisect(blocked, free, free + step_m)[0]


def _deepest(d1: np.ndarray, d2: np.ndarray) -> float:
    """The deepest interpenetration (m, 0 where none) of two arrays of signed distances."""
    return float(max(0.0, -min(d1.min(initial=np.inf), d2.min(initial=np.inf))))


def _bisect(
    flips: Callable[[float], bool], lo: float, hi: float, tolerance: float = 0.00025
) -> tuple[float, float]:
    """Narrow [lo, hi], where ``flips`` is false at lo and true at hi, to ``tolerance``."""
    while hi - lo > tolerance:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if flips(mid) else (mid, hi)
    return lo, hi
