"""What an object's observed cloud says about its category: before any fit, its size on the
table and whether its top is open (a cup's, mug's or bowl's inside in view); after them,
whether a fitted mug's handle lies on what was seen.

The fit residual alone cannot tell a cup from a can when the handle or the inside is a small
part of the view; the first cues rule categories out before the fits compete, the handle cue
decides between a mug and a cup after them (shape.py).
"""

from __future__ import annotations

import numpy as np

from ..models.grasping.model_free import horizontal_frame
from ..models.shape.model import ShapeModel

# Categories whose top is closed: an object whose inside is in view is none of them.
CLOSED_TOP = frozenset({"can", "box", "bottle"})
OPEN_INSIDE = 0.2  # inward-facing share of the side points above which the top is open
# Categories whose footprint is round when upright, and the most elongated one they show.
ROUND = frozenset({"can", "bowl", "plate"})
ROUND_MAX_ASPECT = 2.2
IN_VIEW_HIDDEN = 0.05  # an outline at most this much not its own (clouds.hidden_share)


def plane_frame_extents(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An upright oriented box around a cloud: pose (4, 4) with z = up, x = principal horizontal
    axis, origin at the box centre; and extents (3,)."""
    rot = horizontal_frame(points, up)
    local = points @ rot
    lo, hi = local.min(0), local.max(0)
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = rot @ ((lo + hi) / 2)
    return pose, hi - lo


def observed_size(
    points: np.ndarray, up: np.ndarray | None, plane_offset: float | None
) -> tuple[float, float] | None:
    """An object's observed height above the support plane n·x + d = 0 and its widest
    horizontal extent, metres; None without a plane. Both are 2-98 percentile spans, so a few
    flying pixels at a silhouette (measured: a wipes canister's full span 15.6 cm for 10.0 cm
    without its 2% farthest points) do not rule its category out. Once per object: every
    category's size prior is checked against it."""
    if up is None or plane_offset is None:
        return None
    height = float(np.percentile(points @ up + plane_offset, 98))
    return height, footprint(points, up)[0]


def footprint(points: np.ndarray, up: np.ndarray) -> tuple[float, float]:
    """The long and the short horizontal span of a cloud (2-98 percentiles along its principal
    horizontal axes), metres."""
    local = points @ horizontal_frame(points, up)[:, :2]  # (P, 2) along the principal axes
    span = np.percentile(local, 98, axis=0) - np.percentile(local, 2, axis=0)
    return float(span.max()), float(span.min())


def round_footprint_ruled_out(points: np.ndarray, up: np.ndarray) -> bool:
    """Is the footprint too elongated for an upright can, bowl or plate? A cylinder seen from
    any side spans at most 2:1 (half of it in view), a meat tin 1.7:1; measured on the
    annotated real frames: cans 1.06-1.32, bowls 1.25-1.44, a rectangular food container
    2.56."""
    long, short = footprint(points, up)
    return long > ROUND_MAX_ASPECT * max(short, 1e-6)


def inside_share(
    points: np.ndarray, up: np.ndarray, plane_offset: float, neighbours: int = 20
) -> float | None:
    """The share of an object's side points (below its top, on a steep surface) whose surface
    faces its vertical axis: the inner wall of a cup, mug or bowl seen from above. A can, box or
    bottle shows only outward faces (measured on the annotated real frames: at most 0.12 for
    closed objects, 0.22-0.98 for the open ones whose inside was in view). Normals by open3d,
    turned towards the camera (the cloud's origin). None when the camera is not above the
    object's top, where no inside can be seen."""
    import open3d as o3d

    up = up / np.linalg.norm(up)
    heights = points @ up + plane_offset
    top = float(np.percentile(heights, 98))
    if plane_offset < top + 0.02 or len(points) < neighbours:  # the camera's height: d
        return None
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    normals = np.asarray(pcd.normals)  # (P, 3)
    flat = points - np.outer(points @ up, up)
    lo, hi = np.percentile(flat, 2, axis=0), np.percentile(flat, 98, axis=0)
    radial = flat - (lo + hi) / 2  # from the vertical axis through the footprint's centre
    radial -= np.outer(radial @ up, up)
    sideways = normals - np.outer(normals @ up, up)
    side = (heights < top - 0.01) & (np.linalg.norm(sideways, axis=1) > 0.5)
    if side.sum() < neighbours:
        return None
    cos = np.einsum("ij,ij->i", sideways[side], radial[side]) / (
        np.linalg.norm(sideways[side], axis=1) * np.linalg.norm(radial[side], axis=1) + 1e-9
    )
    inward = cos < -0.5  # facing the axis, not a long flat face at right angles to it
    return float(inward.mean())


# A category with a handle -> the one it is without it: a mug whose handle is out of view is,
# as far as the frame shows, a cup (and the annotated real frames accept "cup" for one).
HANDLED = {"mug": "cup"}


def handle_points(model: ShapeModel, margin_m: float = 0.004) -> np.ndarray:
    """Indices of a handled model's handle among its points (K,): on its mean shape, those that
    stand out along the direction of the point farthest from the up axis by more than
    ``margin_m`` past the body's radius on the opposite side. (The bundled mug: 649 of its
    11,044 points, 46-67 mm out against a body of 42.) Computed on the mean shape, valid for
    every instance: the model's points correspond across its shapes."""
    n = model.num_points
    pts = model.canonical_points + model.pca_mean.reshape(n, 3)
    up = np.asarray(model.up_axis, float) / np.linalg.norm(model.up_axis)
    radial = pts - np.outer(pts @ up, up)  # (N, 3) from the up axis through the origin
    r = np.linalg.norm(radial, axis=1)
    toward = radial[int(np.argmax(r))] / max(float(r.max()), 1e-9)
    side = radial @ toward
    back = side < 0.0
    if not back.any():
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(side > r[back].max() + margin_m)


def handle_seen(
    completed: np.ndarray, handle: np.ndarray, points: np.ndarray, near_m: float = 0.004
) -> float:
    """The share of a fitted shape's handle points (``completed[handle]``, cloud frame) with an
    observed point (``points`` (P, 3)) within ``near_m``: 0 for a handle the fit put where the
    camera saw nothing of it."""
    if len(handle) == 0 or len(points) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    return float((cKDTree(points).query(completed[handle])[0] <= near_m).mean())
