"""Model-free grasp candidates from an object's points: the grasps an object gets when no
category explains it, or when every transferred grasp is blocked.

Three families, sampled densely because in clutter most of them are blocked by a neighbour
and the collision checks (batched, see collision.py) are cheap next to a missed object:
- from above, closing across the object at 12 yaws (and at three places along a long one);
- from the side, at 8 horizontal approach directions;
- on the rim, from above with one finger inside: what an open container wider than the
  stroke (a wide cup, a bowl, a basket) admits. On a closed object the inner finger lands on
  its top, which the grasp stage's own-point check rejects.
A fourth, ``leaning_grasps``, is the top grasps leaning away from the vertical, for when every
upright one is blocked by a taller neighbour.
Widths are 2-98 percentile spans, so a few stray points do not push a graspable object over
the stroke; the grasp stage opens a grasp whose finger would still land on the object.
"""

from __future__ import annotations

import numpy as np

from ..shape.rotations import axis_angle
from .gripper import Gripper, grasp_frame

TOP_YAWS = 12
SIDE_DIRECTIONS = 8
RIM_AZIMUTHS = 8
RIM_WIDTH_M = 0.03  # the opening across a rim: walls up to ~15 mm thick fit between the pads
RIM_BAND_M = 0.015  # the points this far below the top are the rim
CLEARANCE_M = 0.01  # a grasp opens this much wider than the span it closes across
# the leans of a top grasp from the vertical, least first (either way about its closing axis)
LEAN_DEG = (20.0, 35.0, 50.0)


def _directions(rot: np.ndarray, count: int, turn: float) -> np.ndarray:
    """``count`` horizontal unit vectors (count, 3) evenly over ``turn`` radians, from the
    first column of ``rot`` (a horizontal_frame) towards its second."""
    angles = np.arange(count) * turn / count
    return np.outer(np.cos(angles), rot[:, 0]) + np.outer(np.sin(angles), rot[:, 1])


def _span(values: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(values, [2.0, 98.0])
    return float(lo), float(hi)


def horizontal_frame(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) columns x, y, up: x the principal horizontal axis of the points."""
    up = up / np.linalg.norm(up)
    flat = points - points.mean(0)
    flat = flat - np.outer(flat @ up, up)
    _, vecs = np.linalg.eigh(flat.T @ flat)
    x = vecs[:, -1] - (vecs[:, -1] @ up) * up
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(up, x), up])


def hidden_depth(
    points: np.ndarray, up: np.ndarray, view: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """Where a partial view cannot say how deep an object is: the surface at the far end of
    what was seen (along the horizontal view direction) is seen edge-on, a silhouette, so the
    back lies behind it. Then (the horizontal view direction, the object's span across the
    view), since the back may reach as far as the object is wide (a 10 cm canister seen from
    the side spans 5-7 cm in depth); None where the far end faces the camera (a box's or a
    can's top, a cup's far inner wall), so the depth was seen."""
    import open3d as o3d

    vh = view - (view @ up) * up
    if np.linalg.norm(vh) < 1e-6 or len(points) < 20:  # looking straight down: depth in view
        return None
    vh = vh / np.linalg.norm(vh)
    along = points @ vh
    lo, hi = _span(along)
    far = along >= hi - 0.15 * (hi - lo)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    facing = np.abs(np.asarray(pcd.normals)[far] @ (view / np.linalg.norm(view)))
    if len(facing) and float(np.median(facing)) >= 0.4:
        return None
    a_lo, a_hi = _span(points @ np.cross(up, vh))
    return vh, a_hi - a_lo


def span_across(
    closing: np.ndarray, lo: float, hi: float, hidden: tuple[np.ndarray, float] | None
) -> float:
    """What a grasp closing along ``closing`` must span of an object whose points span
    [lo, hi] along it: that, or where the back is hidden (``hidden_depth``), the object's width
    in proportion to how much the grasp closes along the view."""
    if hidden is None:
        return hi - lo
    vh, across = hidden
    return max(hi - lo, abs(float(closing @ vh)) * across)


def model_free_grasps(
    points: np.ndarray,
    up: np.ndarray,
    gripper: Gripper,
    margin: float = CLEARANCE_M,
    view: np.ndarray | None = None,
) -> list[tuple[np.ndarray, float, str]]:
    """Grasp candidates (pose (4, 4) gripper -> points' frame, opening width, family) for an
    object's points (P, 3), best guesses first: top grasps across the narrowest span first.
    ``view``: the camera's viewing direction onto a partial view's points, so a grasp closing
    along a hidden depth counts the object as deep as it is wide (see hidden_depth)."""
    if len(points) < 10:
        return []
    rot = horizontal_frame(points, up)
    up = rot[:, 2]
    heights = points @ up
    bottom, top = _span(heights)
    tall = top - bottom
    hidden = hidden_depth(points, up, view) if view is not None else None
    out: list[tuple[np.ndarray, float, str]] = []

    # from above: pads half a pad deep below the top, or 60% of a low object's height
    depth = min(gripper.pad_depth_m / 2 + 0.01, tall * 0.6)
    tops = []
    for closing in _directions(rot, TOP_YAWS, np.pi):
        along = np.cross(up, closing)
        lo, hi = _span(points @ closing)
        width = span_across(closing, lo, hi, hidden) + margin
        if width > gripper.stroke_m:
            continue
        a_lo, a_hi = _span(points @ along)
        length = a_hi - a_lo
        # a long object is also tried a quarter of its length either side of its middle
        places = (0.0, -0.25, 0.25) if length > 4 * gripper.pad_width_m else (0.0,)
        for f in places:
            tcp = (
                closing * (lo + hi) / 2
                + along * ((a_lo + a_hi) / 2 + f * length)
                + up * (top - depth)
            )
            tops.append((width, f != 0.0, grasp_frame(-up, closing, tcp)))
    tops.sort(key=lambda t: (t[1], t[0]))  # middles first, the narrowest span first
    out += [(pose, width, "top") for width, _, pose in tops]

    # from the side: the pads' centre half a pad in from the near face, at mid-height (and
    # high enough that the fingers, pad_width across, keep off what the object stands on)
    height = max((bottom + top) / 2, bottom + gripper.pad_width_m / 2 + 0.005)
    for approach in _directions(rot, SIDE_DIRECTIONS, 2 * np.pi):
        closing = np.cross(up, approach)
        lo, hi = _span(points @ closing)
        width = span_across(closing, lo, hi, hidden) + margin
        if width > gripper.stroke_m:
            continue
        near, far = _span(points @ approach)
        inset = min((far - near) / 2, gripper.pad_depth_m / 2)
        tcp = closing * (lo + hi) / 2 + approach * (near + inset) + up * height
        out.append((grasp_frame(approach, closing, tcp), width, "side"))

    # on the rim, from above: the outer pad just outside the top band's edge; not where the
    # back is hidden, since the inner finger would go down where nothing was seen (a closed
    # canister's lid)
    band = points[heights >= top - RIM_BAND_M]
    if len(band) >= 10 and hidden is None:
        centre = np.median(band, axis=0)
        centre = centre - (centre @ up) * up
        rim_depth = min(gripper.pad_depth_m / 2 + 0.005, tall * 0.6)
        for radial in _directions(rot, RIM_AZIMUTHS, 2 * np.pi):
            edge = float(np.percentile((band - centre) @ radial, 98))
            if edge < RIM_WIDTH_M:  # a narrow object: the top grasps take it whole
                continue
            tcp = centre + radial * (edge + 0.008 - RIM_WIDTH_M / 2) + up * (top - rim_depth)
            out.append((grasp_frame(-up, radial, tcp), RIM_WIDTH_M, "rim"))
    return out


def leaning(pose: np.ndarray, degrees: float) -> np.ndarray:
    """A grasp (4, 4) turned by ``degrees`` about its own closing axis (x) through its TCP: the
    pads close across the same span, square to the same faces, while the approach and the
    palm lean away from where they were."""
    out = pose.copy()
    out[:3, :3] = axis_angle(pose[:3, 0], np.deg2rad(degrees)) @ pose[:3, :3]
    return out


def leaning_grasps(
    candidates: list[tuple[np.ndarray, float, str]],
) -> list[tuple[np.ndarray, float, str]]:
    """The top grasps among ``candidates`` (``model_free_grasps``' pose, width, family) leaning
    LEAN_DEG either way about their closing axis, least lean first; family "leaning".

    Why: a palm 15 cm across above a low object is blocked by any taller neighbour within
    half that: on a real cluttered table (tabletop_06) an eraser lying on a box beside a 22 cm
    tin had every upright grasp's palm in the tin (110-330 of its points), and leaning ones
    clear it with the pads on the same faces. Only tried where every upright grasp is blocked
    (pipelines/grasp.py): they rank after them by their top-down share otherwise."""
    tops = [(pose, width) for pose, width, family in candidates if family == "top"]
    return [
        (leaning(pose, sign * deg), width, "leaning")
        for deg in LEAN_DEG
        for sign in (1.0, -1.0)
        for pose, width in tops
    ]


def narrowest_span(points: np.ndarray, up: np.ndarray, view: np.ndarray | None = None) -> float:
    """The narrowest horizontal span of an object over the top grasps' yaws (metres), a hidden
    depth counted as model_free_grasps counts it: what a parallel-jaw gripper would have to
    open, less its clearance, to take it from above."""
    rot = horizontal_frame(points, up)
    hidden = hidden_depth(points, rot[:, 2], view) if view is not None else None
    closings = _directions(rot, TOP_YAWS, np.pi)
    return min(span_across(c, *_span(points @ c), hidden) for c in closings)
