"""Joining proposals that are parts of one object. The boundary cues over-cut where one object
bends or hides itself: a cup's or bowl's inside, seen over its front rim, is cut from its
outside; a mug's handle from its body; a real camera's smoothed depth turns a rim into a
slope whose foot reads as a crease. Such a part does not stand on the table by itself, and it
is the colour of the part it joins, which two objects, one resting on the other, rarely are.
Pieces too small to be objects join their neighbour whatever their colour."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..image_boxes import box_of
from .masks import dilate
from .proposals import renumber


@dataclass(frozen=True)
class MergeConfig:
    min_object_px: int = 150  # a region smaller than this is a piece of its neighbour (640x480)
    max_colour_distance: float = 0.05  # chromaticity (r, g of r+g+b) distance of one object
    # and the change across the border: measured on adjacent regions of OSD learn and our
    # synthetic clutter, one object's parts change by at most 0.02 (90th percentile), two
    # objects' by 0.01-0.015 and more (10th percentile); the overall colour rules out most of
    # the overlap
    max_border_change: float = 0.02
    standing_factor: float = 0.7  # both limits for a part that stands on the table too
    min_border_fraction: float = 0.1  # of the part's outline shared with what it joins
    # a small part (at most this share of the whole) may share less: a mug's handle meets its
    # body at two short junctions
    part_fraction: float = 0.25
    part_border_fraction: float = 0.03
    band_px: int = 5  # colour is compared this far either side of a shared border
    # a part within its whole's footprint on the table (this share of its points, the
    # footprint grown by the margin) and its height range (its low tenth below the whole's
    # upper quarter, its top at most rise_m over the whole's), of a colour not far from it,
    # joins as well: a cup's inside, a mug's rim, the lower half of a brick cut by a crease;
    # for a round whole, its circle stands in for its footprint (see within_round)
    footprint_share: float = 0.8
    footprint_margin_m: float = 0.005
    within_colour_distance: float = 0.1
    rise_m: float = 0.01
    max_round_radius_m: float = 0.15  # a round whole (a cup, a bowl) is at most this wide
    # a part rising out of its whole joins it when it is this small beside it, rises at most
    # this much and is this close in colour: a feature of the whole, not a thing put on it
    feature_share: float = 0.35
    feature_rise_m: float = 0.03
    feature_colour_distance: float = 0.03
    # a small part that carries its whole's surface on convexly (a bottle's cap, a marker's
    # cap, a toy's tip) joins it: together they are no more concave than each alone, within
    # this much (measured on the real frames: caps and tips 1-3.2 mm, a marker standing in a
    # mug 29 mm, a cup beside a can 21 mm)
    cap_max_px: int = 1500  # at most this big (640x480)
    cap_fraction: float = 0.5  # and at most this share of its whole
    cap_concavity_m: float = 0.004
    cap_colour_distance: float = 0.1  # and not far in colour (a marker lying by a box is)
    # or of one hue: a toy's red tip on its orange body differs in saturation, not hue
    # (chromaticity 0.19 apart, hue 0.6 deg in bin_sequence/000)
    cap_hue_deg: float = 10.0  # hues less than this apart (0: no hue test)
    min_saturation: float = 0.15  # a hue is only read off regions this colourful (0..1)
    base_height_m: float = 0.02  # a region with pixels this low over the table stands there
    min_base_px: int = 10
    # two faces of one object, one washed out by the light: of one hue, one this many times
    # as saturated as the other (a lying brick's top over its front, tabletop_04: hues 53 and
    # 50 deg, saturation 0.27 and 0.60, chromaticity 0.098 apart), join where they share this
    # much of the smaller one's outline, end at one height (their 95th-percentile heights
    # within face_rise_m: the brick's 35 and 32 mm; a thing standing on another rises out of
    # it) and together are nearly convex (the brick's faces 7.7 mm; two cans side by side
    # meet in a crease centimetres deep). A bowl's front lip beside its lit inside differs
    # less (0.24 against 0.34) and is left to the other tests (joined to the bowl with its
    # shaker, it hid the shaker's support face from stacking.py)
    face_saturation_ratio: float = 1.6
    face_border_fraction: float = 0.3
    face_rise_m: float = 0.01
    face_concavity_m: float = 0.01
    # two standing regions of one colour that meet, however briefly, and are no more concave
    # together than apart: the walls of one open box or bin, cut apart along the depth step
    # where the near walls hide its floor and meet the far walls at the corners only (on
    # rendered open boxes, SYNTHETIC: 14-71 px of border, 1-9% of the outline, chromaticity
    # 0.001-0.005 apart, 0.1-0.9 mm more concave together; two objects side by side meet
    # in a crease centimetres deep)
    wall_border_px: int = 10  # at least this much border (640x480)
    wall_concavity_m: float = 0.004
    # a region rising this far above the wall of an open round container, well within it,
    # stands in the container (see stands_in): no colour or geometry test joins the two
    contained_rise_m: float = 0.015
    contained_fit: float = 0.1  # a round wall's points lie this share of its radius from it
    contained_cover_deg: float = 90.0  # ... around this much of its circle
    contained_gap_m: float = 0.01  # what rises over the rim stands this far inside it
    contained_far_share: float = 0.3  # ... and this share of the wall lies beyond its axis
    contained_top_m: float = 0.01  # two pieces of the container's wall end at one rim


def adjacency(labels: np.ndarray) -> dict[tuple[int, int], int]:
    """Shared border length in pixel pairs (4-neighbours) of each pair of touching regions
    (a < b)."""
    flat_pairs = []
    for a, b in ((labels[:, :-1], labels[:, 1:]), (labels[:-1, :], labels[1:, :])):
        a, b = a.ravel(), b.ravel()
        touch = (a > 0) & (b > 0) & (a != b)
        lo, hi = np.minimum(a[touch], b[touch]), np.maximum(a[touch], b[touch])
        flat_pairs.append(lo.astype(np.int64) * (int(labels.max()) + 1) + hi)
    keys = np.concatenate(flat_pairs)
    if len(keys) == 0:
        return {}
    uniq, counts = np.unique(keys, return_counts=True)
    n = int(labels.max()) + 1
    return {(int(k // n), int(k % n)): int(c) for k, c in zip(uniq, counts, strict=True)}


def chromaticity(color: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(r, g) chromaticity (2,) of the masked pixels' summed colour: colour without
    brightness, so a shaded inside matches its lit outside; summed, so dark pixels (whose
    ratios are noise) weigh little."""
    total = color[mask].astype(np.float64).sum(0)
    return total[:2] / max(float(total.sum()), 1.0)


def hue(color: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Hue (degrees) and saturation (0..1) of the masked pixels' mean colour on the opponent
    axes (red against green and blue, green against blue): a washed-out face and a deeply
    shaded one of one object differ in saturation and chromaticity, and keep its hue."""
    c = color[mask].astype(np.float64) / 255.0
    if len(c) == 0:
        return 0.0, 0.0
    r, g, b = c.mean(axis=0)
    a, bb = r - 0.5 * (g + b), np.sqrt(3.0) / 2.0 * (g - b)
    return float(np.degrees(np.arctan2(bb, a))), float(np.hypot(a, bb))


def outline_length(mask: np.ndarray) -> int:
    """Pixel pairs (4-neighbours) across the mask's outline."""
    m = np.pad(mask, 1)
    return int((m[:, 1:] != m[:, :-1]).sum() + (m[1:, :] != m[:-1, :]).sum())


def same_colour(
    labels: np.ndarray,
    color: np.ndarray,
    part: int,
    whole: int,
    chroma: dict[int, np.ndarray],
    stands: bool,
    config: MergeConfig,
    core: np.ndarray,
) -> bool:
    """Is ``part`` the colour of ``whole``, over all of it and across their border? Across a
    cut inside one object the colour carries on; across two objects' border it changes, even
    where each object is many colours over its whole (a printed box). A part that stands on
    the table by itself must match more closely (two objects side by side both stand; a mug's
    inside, which reaches down to its floor, does too). ``chroma``: each region's overall
    :func:`chromaticity`; ``core``: the pixels whose colour speaks for their region."""
    k = config.standing_factor if stands else 1.0
    if np.linalg.norm(chroma[part] - chroma[whole]) > k * config.max_colour_distance:
        return False
    # the bands, in the box around the part grown by the band (all a band can reach)
    box = box_of(labels == part, config.band_px + 1)
    lp, lw, c = labels[box] == part, labels[box] == whole, color[box]
    own = core[box]
    near_whole = ndimage.binary_dilation(lw, iterations=config.band_px) & lp & own
    near_part = ndimage.binary_dilation(lp, iterations=config.band_px) & lw & own
    change = np.linalg.norm(chromaticity(c, near_whole) - chromaticity(c, near_part))
    return bool(change <= k * config.max_border_change)


def within_footprint(part_xy: np.ndarray, whole_xy: np.ndarray, margin: float) -> float:
    """The share of ``part_xy`` (P, 2, on the table) inside the convex hull of ``whole_xy``
    (W, 2) grown by about ``margin`` (see :func:`inside_footprint`)."""
    return float(inside_footprint(part_xy, whole_xy, margin).mean())


def hull_depth(points: np.ndarray, hull_of: np.ndarray) -> np.ndarray | None:
    """How deep each of ``points`` (P, D) lies inside the convex hull of ``hull_of`` (M, D),
    D = 2 or 3: the distance to its nearest facet's plane, negative outside (P,); None when
    the hull has no area or volume. Tested against the facets' half-planes (P x facets,
    vectorised): a Delaunay point location took 25 ms a call on an object's footprint."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(
            hull_of
        ).equations  # (E, D + 1): unit normal n, offset c; inside n.x + c <= 0
    except (QhullError, ValueError):
        return None
    return -(points @ eq[:, :-1].T + eq[:, -1]).max(axis=1)


def inside_footprint(points: np.ndarray, footprint: np.ndarray, margin: float) -> np.ndarray:
    """Which of ``points`` (P, 2) lie inside the convex hull of ``footprint`` (F, 2) grown by
    ``margin`` (each edge pushed out): (P,) bool, all False when the footprint has no area."""
    depth = hull_depth(points, footprint)
    return np.zeros(len(points), dtype=bool) if depth is None else depth >= -margin


def within_round(
    part_xy: np.ndarray, whole_xy: np.ndarray, margin: float, max_radius: float
) -> float:
    """The share of ``part_xy`` (P, 2) inside the circle that ``whole_xy`` (W, 2) lies on, when
    it lies on one (a least-squares circle, at most ``max_radius``, the points' median distance
    from it under a quarter of the radius); 0 otherwise. What a round container's outside
    shows of it is an arc of its rim, not its footprint: its inside, seen over the front rim,
    lies behind that arc, out of the arc's hull but inside its circle."""
    x, y = whole_xy[:, 0], whole_xy[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    (c0, c1, c2), *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    cx, cy = c0 / 2.0, c1 / 2.0
    r2 = c2 + cx * cx + cy * cy
    if not 0.0 < r2 <= max_radius**2:
        return 0.0
    r = float(np.sqrt(r2))
    if np.median(np.abs(np.hypot(x - cx, y - cy) - r)) > 0.25 * r:
        return 0.0
    return float((np.hypot(part_xy[:, 0] - cx, part_xy[:, 1] - cy) <= r + margin).mean())


def _lies_within(
    part: int,
    whole: int,
    planar: dict[int, np.ndarray],
    heights: dict[int, np.ndarray],
    chroma: dict[int, np.ndarray],
    config: MergeConfig,
) -> bool:
    """Is ``part`` a piece of ``whole`` by the geometry (see MergeConfig.footprint_share)?"""
    if len(planar[part]) < 3 or len(planar[whole]) < 3:
        return False
    colour = np.linalg.norm(chroma[part] - chroma[whole])
    if colour > config.within_colour_distance:
        return False
    lo_p, hi_p = np.percentile(heights[part], [10, 90])
    lo_w, hi_w = np.percentile(heights[whole], [75, 95])
    share, margin = config.footprint_share, config.footprint_margin_m
    if hi_p > hi_w + config.rise_m:
        # it rises out of the whole: another object (a shaker in a bowl), unless it is a
        # small feature of the whole's own colour on its top (a brick's studs, a knob)
        feature = bool(
            len(planar[part]) <= config.feature_share * len(planar[whole])
            and hi_p <= hi_w + config.feature_rise_m
            and colour <= config.feature_colour_distance
        )
        return feature and within_footprint(planar[part], planar[whole], margin) >= share
    # high and within a round whole's circle, not rising out of it: the top of its inside,
    # seen over the front rim (a mug's inner wall), not something resting on it
    if within_round(planar[part], planar[whole], margin, config.max_round_radius_m) >= share:
        return True
    if lo_p >= lo_w:
        return False  # it stands on top of the whole: another object (an eraser on a box)
    return within_footprint(planar[part], planar[whole], margin) >= share


def _concavity_m(depth: np.ndarray | None) -> float:
    """How deep points lie inside a convex hull (their :func:`hull_depth`): the 90th
    percentile, metres; 0 for the points of a convex surface, a dent's depth for a concave
    one, 0 when there is no hull."""
    return 0.0 if depth is None else float(np.percentile(depth, 90))


def convex_gain_m(
    xy: dict[int, np.ndarray], hs: dict[int, np.ndarray], part: int, whole: int
) -> float:
    """How much more concave two regions are together than apart (metres, the worse of the
    two), from their points along the table (``xy``) and heights (``hs``): about 0 when one
    carries the other's surface on convexly (a cap on a bottle), centimetres when they meet
    in a crease (a can beside a cup) or one stands in the other (a marker in a mug)."""
    if len(hs[part]) < 10 or len(hs[whole]) < 10:
        return np.inf
    # at most about 1,000 points a region: a hull's dents do not need more (3 ms a pair else)
    p = np.column_stack([xy[part], hs[part]])[:: max(1, len(hs[part]) // 1000)]
    w = np.column_stack([xy[whole], hs[whole]])[:: max(1, len(hs[whole]) // 1000)]
    both = np.vstack([p, w])
    joined = hull_depth(both, both)  # one hull of the union for both regions' points
    in_p, in_w = (None, None) if joined is None else (joined[: len(p)], joined[len(p) :])
    return max(
        _concavity_m(in_p) - _concavity_m(hull_depth(p, p)),
        _concavity_m(in_w) - _concavity_m(hull_depth(w, w)),
    )


def _same_hue(a: tuple[float, float], b: tuple[float, float], config: MergeConfig) -> bool:
    """Are two regions' :func:`hue` readings (hue, saturation) both colourful and of one hue?"""
    (ha, sa), (hb, sb) = a, b
    gap = abs((ha - hb + 180.0) % 360.0 - 180.0)
    return bool(min(sa, sb) >= config.min_saturation and gap < config.cap_hue_deg)


def _faces_of_one_object(
    part: int,
    whole: int,
    hues: dict[int, tuple[float, float]],
    xy: dict[int, np.ndarray],
    hs: dict[int, np.ndarray],
    config: MergeConfig,
) -> bool:
    """Are ``part`` and ``whole`` two faces of one object, one of them in the light: one hue,
    one far more saturated, ending at one height and nearly convex together (see
    MergeConfig.face_saturation_ratio)? The border share is the caller's test."""
    lo, hi = sorted((hues[part][1], hues[whole][1]))
    if not _same_hue(hues[part], hues[whole], config) or hi < config.face_saturation_ratio * lo:
        return False
    if len(hs[part]) < 10 or len(hs[whole]) < 10:
        return False
    rise = abs(np.percentile(hs[part], 95) - np.percentile(hs[whole], 95))
    return bool(
        rise <= config.face_rise_m and convex_gain_m(xy, hs, part, whole) <= config.face_concavity_m
    )


def _walls_of_one_container(
    labels: np.ndarray,
    color: np.ndarray,
    part: int,
    whole: int,
    border: int,
    chroma: dict[int, np.ndarray],
    xy: dict[int, np.ndarray],
    hs: dict[int, np.ndarray],
    stands: np.ndarray,
    px2: float,
    config: MergeConfig,
    core: np.ndarray,
) -> bool:
    """Are ``part`` and ``whole``, both standing on the table, the walls of one container
    (see MergeConfig.wall_border_px): of one colour by the standing test, meeting along at
    least wall_border_px, and convex together?"""
    if border < config.wall_border_px * np.sqrt(px2):
        return False
    if stands[part] < config.min_base_px or stands[whole] < config.min_base_px:
        return False
    if not same_colour(labels, color, part, whole, chroma, True, config, core):
        return False
    return convex_gain_m(xy, hs, part, whole) <= config.wall_concavity_m


def round_wall(
    xy: np.ndarray, h: np.ndarray, centre: np.ndarray
) -> tuple[np.ndarray, float, float, float]:
    """The upright cone (a cylinder when straight) that points along the table ``xy`` (N, 2)
    at heights ``h`` (N,) lie on: its axis (2,), its radius at their mean height and its
    widening per metre of height, and the points' median distance from it. Two starts, the
    points' circle and ``centre`` (2,): a bowl's inner wall seen from above is an arc whose
    radius shrinks towards the floor (tabletop_02's, 6 cm at the rim and 3 cm low down),
    which fits no circle in the plane, and its algebraic circle misleads.

    Gauss-Newton, reweighted as a soft L1 loss (the flying pixels at a wall's edges do not
    pull the cone off it), on at most 300 of the points: scipy's least_squares took 10 ms a
    pair, a fifth of a cluttered frame's segmentation, for the same fits."""
    step = max(1, len(h) // 300)  # a cone has four parameters: 300 points are plenty
    xy, h = xy[::step], h[::step] - float(h.mean())
    x, y = xy[:, 0], xy[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    (c0, c1, _), *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    best: tuple[np.ndarray, float, float, float] | None = None
    for c in (np.array([c0 / 2.0, c1 / 2.0]), np.asarray(centre, np.float64)):
        p = np.array([c[0], c[1], np.median(np.hypot(x - c[0], y - c[1])), 0.0])
        for _ in range(15):
            dx, dy = x - p[0], y - p[1]
            d = np.maximum(np.hypot(dx, dy), 1e-9)
            r = d - (p[2] + p[3] * h)  # (N,) distance off the cone, along the table
            jac = np.column_stack([-dx / d, -dy / d, -np.ones_like(d), -h])  # (N, 4)
            w = 1.0 / np.sqrt(1.0 + (r / 0.003) ** 2)  # soft L1 at 3 mm
            jw = jac * w[:, None]
            p = p - np.linalg.solve(jw.T @ jac + 1e-12 * np.eye(4), jw.T @ r)
        residual = float(np.median(np.abs(np.hypot(x - p[0], y - p[1]) - (p[2] + p[3] * h))))
        if best is None or residual < best[3]:
            best = (p[:2].copy(), float(p[2]), float(p[3]), residual)
    assert best is not None
    return best


def _cover(xy: np.ndarray, centre: np.ndarray) -> float:
    """The angle (radians) of the smallest sector about ``centre`` (2,) that holds ``xy``
    (N, 2)."""
    around = np.sort(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    gaps = np.diff(np.concatenate([around, around[:1] + 2.0 * np.pi]))
    return float(2.0 * np.pi - gaps.max())


def stands_in(
    inner: int,
    wall: int,
    xy: dict[int, np.ndarray],
    hs: dict[int, np.ndarray],
    config: MergeConfig,
) -> bool:
    """Does ``inner`` stand in an open round container of which ``wall`` is seen? It does when
    it rises ``contained_rise_m`` above the wall's top (95th percentiles); the wall lies on an
    upright cone (round_wall: a radius of at most max_round_radius_m, its points within
    contained_fit of that radius of it, around contained_cover_deg of its axis) and shows its
    inside (contained_far_share of it beyond the axis, seen from the camera); and what of
    ``inner`` rises over the rim stands contained_gap_m inside it (footprint_share of those
    points). Why: a shaker standing in a bowl (tabletop_02) is the bowl's colour in
    chromaticity (a dark print, 0.009-0.032 from the bowl's inner walls), and the bowl's back
    wall joined it by colour: the shaker's cloud was then 105 mm wide and no category's, and
    the bowl lost its wall. A container's own parts end at one rim; a bottle's neck stands
    within its body, which shows only its near side (0.01-0.06 of it beyond the axis on the
    synthetic tables of tests/test_segmentation, 0.77-0.86 for the bowl's inner walls)."""
    if len(hs[inner]) < 10 or len(hs[wall]) < 10:
        return False
    rise = np.percentile(hs[inner], 95) - np.percentile(hs[wall], 95)
    if rise < config.contained_rise_m:
        return False
    top = hs[inner] >= np.percentile(hs[inner], 80)
    centre = np.median(xy[inner][top], axis=0)
    # first, cheaply: a wall around it spans a good part of a turn about its top's centre
    # (tabletop_02's bowl walls 91-103 degrees about the shaker, off the bowl's axis)
    if _cover(xy[wall], centre) < np.radians(config.contained_cover_deg) / 1.5:
        return False
    axis, radius, widening, residual = round_wall(xy[wall], hs[wall], centre)
    if not 0.0 < radius <= config.max_round_radius_m or residual > config.contained_fit * radius:
        return False
    if _cover(xy[wall], axis) < np.radians(config.contained_cover_deg):
        return False
    # an open container shows its inside: the far side of its wall, seen over the near rim
    # (a bottle's body, whose neck stands within it, shows only its near side). The camera
    # stands over planar (0, 0): the planar positions are its frame's points along the table
    towards = -axis / max(float(np.linalg.norm(axis)), 1e-9)  # (2,) from the axis to it
    if np.mean((xy[wall] - axis) @ towards < 0.0) < config.contained_far_share:
        return False
    # what rises over the rim stands well inside it: a mug's own body, over an inner wall
    # seen below its rim, is the wall's thickness outside that wall's cone
    rim = np.percentile(hs[wall], 95)
    over = xy[inner][hs[inner] > rim]
    if len(over) < 10:
        return False
    rim_radius = radius + widening * (rim - hs[wall].mean())
    apart = np.hypot(over[:, 0] - axis[0], over[:, 1] - axis[1])
    return bool(np.mean(apart <= rim_radius - config.contained_gap_m) >= config.footprint_share)


def _container_walls(
    walls: dict[int, set[int]],
    areas: np.ndarray,
    chroma: dict[int, np.ndarray],
    hs: dict[int, np.ndarray],
    config: MergeConfig,
) -> list[tuple[float, int, int]]:
    """Merge candidates (priority, part, whole) for the wall pieces of one container that an
    object standing in it (``walls``: each such object's walls, see stands_in) parts: of one
    colour and ending at one rim (95th-percentile heights within contained_top_m)."""
    out = []
    for pieces in walls.values():
        ordered = sorted(pieces)
        for i, a in enumerate(ordered):
            for b in ordered[i + 1 :]:
                if np.linalg.norm(chroma[a] - chroma[b]) > config.max_colour_distance:
                    continue
                if (
                    abs(np.percentile(hs[a], 95) - np.percentile(hs[b], 95))
                    > config.contained_top_m
                ):
                    continue
                part, whole = (a, b) if areas[a] <= areas[b] else (b, a)
                out.append((1.0, part, whole))
    return out


def merge_parts(
    labels: np.ndarray,
    color: np.ndarray,
    height: np.ndarray,
    over_table: np.ndarray,
    planar: np.ndarray,
    config: MergeConfig = MergeConfig(),
    min_object_px: int | None = None,
    core: np.ndarray | None = None,
) -> np.ndarray:
    """Labels (H, W) with parts joined to their object, renumbered 1..n (largest first).
    ``height`` (H, W) above the table (NaN unknown), ``over_table`` (H, W) bool, ``planar``
    (H, W, 2) each pixel's position along the table (NaN unknown). ``core`` (H, W) bool: the
    pixels whose geometry and colour speak for their region (default all): regions grown to
    touch their neighbours would otherwise bring their neighbours' footprint with them, and
    the table seen through a handle's loop its colour."""
    core = np.ones(labels.shape, dtype=bool) if core is None else core
    labels = labels.copy()
    small = config.min_object_px if min_object_px is None else min_object_px
    px2 = small / config.min_object_px  # the image's pixel count over 640x480's
    with np.errstate(invalid="ignore"):
        low = (height < config.base_height_m) & over_table
    # stands_in of a pair, kept while neither region changes (a merge changes the whole's
    # area): most pairs are asked again each round
    known: dict[tuple[int, int, int, int], bool] = {}

    def inside(inner: int, wall: int) -> bool:
        key = (inner, wall, int(areas[inner]), int(areas[wall]))
        if key not in known:
            known[key] = stands_in(inner, wall, xy, hs, config)
        return known[key]

    # rounds: every region joins at most one other per round, best candidates first, so a
    # frame with hundreds of pieces takes a few rounds, not one pass per merge
    while True:
        adj = adjacency(labels)
        if not adj:
            break
        areas = np.bincount(labels.ravel())
        stands = np.bincount(labels.ravel(), weights=low.ravel(), minlength=len(areas))
        boxes = ndimage.find_objects(labels)
        involved = {k for pair in adj for k in pair}
        outline, chroma, hues, xy, hs = {}, {}, {}, {}, {}
        for k in involved:
            box = boxes[k - 1]
            region = labels[box] == k
            outline[k] = outline_length(region)
            m = region & core[box]
            chroma[k] = chromaticity(color[box], m)
            hues[k] = hue(color[box], m)
            hk, pk = height[box][m], planar[box][m]
            ok = np.isfinite(hk)
            hs[k], xy[k] = hk[ok][::4], pk[ok][::4]  # every fourth pixel is plenty
        candidates: list[tuple[float, int, int]] = []  # (priority, part, whole)
        walls: dict[int, set[int]] = {}  # an object standing in a container: its walls seen
        for (a, b), border in adj.items():
            part, whole = (a, b) if areas[a] <= areas[b] else (b, a)
            if areas[part] < small:
                prio = 2.0 + border / 1e6  # a piece: to its longest-bordering neighbour
            elif inside(part, whole):
                walls.setdefault(part, set()).add(whole)
                continue
            elif inside(whole, part):
                walls.setdefault(whole, set()).add(part)
                continue
            elif border >= outline[part] * (
                config.part_border_fraction
                if areas[part] <= config.part_fraction * areas[whole]
                else config.min_border_fraction
            ) and (
                same_colour(
                    labels,
                    color,
                    part,
                    whole,
                    chroma,
                    stands[part] >= config.min_base_px,
                    config,
                    core,
                )
                or _lies_within(part, whole, xy, hs, chroma, config)
                or (
                    border >= config.face_border_fraction * outline[part]
                    and _faces_of_one_object(part, whole, hues, xy, hs, config)
                )
                or (
                    areas[part] <= config.cap_fraction * areas[whole]
                    and areas[part] <= config.cap_max_px * px2
                    and (
                        np.linalg.norm(chroma[part] - chroma[whole]) <= config.cap_colour_distance
                        or _same_hue(hues[part], hues[whole], config)
                    )
                    and convex_gain_m(xy, hs, part, whole) <= config.cap_concavity_m
                )
            ):
                prio = 1.0 + border / 1e6
            elif _walls_of_one_container(
                labels, color, part, whole, border, chroma, xy, hs, stands, px2, config, core
            ):
                prio = 1.0 + border / 1e6
            else:
                continue
            candidates.append((prio, part, whole))
        candidates += _container_walls(walls, areas, chroma, hs, config)
        if not candidates:
            break
        relabel = np.arange(len(areas))
        touched: set[int] = set()
        for _, part, whole in sorted(candidates, reverse=True):
            if part in touched or whole in touched:
                continue
            relabel[part] = whole
            touched.update((part, whole))
        labels = relabel[labels]
    return renumber(labels)


def relabel_like(labels: np.ndarray, joined: np.ndarray) -> np.ndarray:
    """``labels`` (H, W) renamed as ``joined`` names them: ``joined`` is a merge of a
    superset of each region of ``labels`` (grown further), so each region takes the label
    ``joined`` has on its pixels. Regions ``joined`` dropped become 0."""
    mapping = np.zeros(int(labels.max()) + 1, dtype=np.int32)
    on = labels > 0
    mapping[labels[on]] = joined[on]
    return renumber(mapping[labels])


def join_flat_bases(
    flat: list[np.ndarray],
    masks: list[np.ndarray],
    color: np.ndarray,
    px: float,
    max_colour_distance: float = 0.05,
) -> list[np.ndarray]:
    """The flat candidates that are not an object's own base: one that touches an object
    found standing (within the margin the colour pass keeps from it, 8 px, and 4 more), lies
    under it within its columns of the image and is its colour (chromaticity within
    ``max_colour_distance``) is that object's lowest part, too low over the table for the
    height cue (a white bowl's foot in tabletop_02: 0.007 away), and joins its mask (in place).
    A marker lying beside a standing one reaches out past its columns, and one lying in front
    of a canister is another colour (0.20 away in tabletop_06): each stays its own object. The
    others are returned."""
    reach = round(12 * px)
    out = []
    for f in flat:
        near = dilate(f, reach)
        touch = [int((near & m).sum()) for m in masks]
        if not touch or max(touch) == 0:
            out.append(f)
            continue
        m = masks[int(np.argmax(touch))]  # the object it touches most
        cols, mcols = np.flatnonzero(f.any(axis=0)), np.flatnonzero(m.any(axis=0))
        within = np.mean((cols >= mcols.min()) & (cols <= mcols.max()))
        below = np.median(np.nonzero(f)[0]) > np.median(np.nonzero(m)[0])
        colour = np.linalg.norm(chromaticity(color, f) - chromaticity(color, m))
        if within >= 0.9 and below and colour <= max_colour_distance:
            m |= f
        else:
            out.append(f)
    return out
