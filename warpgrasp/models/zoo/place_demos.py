"""The bundled placement demonstrations, recorded on the canonical shapes (latent 0, scale 1)
by placing one model on the other and lowering it until it rests there:

- ``mug_on_tree``: a mug hung by its handle on the tree's highest branch (branch 0, +x), the
  hole's axis along the branch, the handle up and the body below it, lowered until the
  handle rests on the branch;
- ``bowl_on_mug``: a bowl upright on the mug's rim, centred on its body;
- ``bottle_in_box``: a bottle standing on the open box's floor, at its centre.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..placing.contact import Contact, Surface
from ..placing.demonstration import PlaceDemonstration, PlaceDemonstrationError, record_placement
from ..placing.rods import rod_from_line
from ..shape.model import ShapeModel

PLACE_DEMO_DIR = Path(__file__).resolve().parent / "place_demos"
TASKS = {
    "mug_on_tree": ("mug", "mug_tree"),
    "bowl_on_mug": ("bowl", "mug"),
    "bottle_in_box": ("bottle", "open_box"),
}
DOWN = np.array([0.0, 0.0, -1.0])


def _surface(model: ShapeModel, pose: np.ndarray) -> Surface:
    verts, faces = model.instance_mesh()
    return Surface.from_mesh(verts @ pose[:3, :3].T + pose[:3, 3], faces, count=60000)


def _translation(t: np.ndarray | list[float]) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = t
    return pose


def _branch(tree: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis point and unit direction of the canonical tree's branch 0 (its points off the post
    on the +x side, above the base), by a line fit."""
    radial = np.linalg.norm(tree[:, :2], axis=1)
    z = tree[:, 2]
    base_top = z.min() + 0.03
    low_post = (z > base_top) & (z < base_top + 0.3 * (z.max() - base_top))
    post_r = float(np.percentile(radial[low_post], 90))
    arm = tree[(radial > 2.5 * post_r) & (tree[:, 0] > 0) & (z > base_top)]  # clear of the post
    if len(arm) < 20:
        raise PlaceDemonstrationError("the canonical tree has no branch along +x")
    centre = arm.mean(0)
    direction = np.linalg.svd(arm - centre)[2][0]
    direction *= np.sign(direction[0])  # outwards
    return centre, direction


def _hole(mug: np.ndarray) -> np.ndarray:
    """Centre of the canonical mug's handle hole (between the body and the handle, +x)."""
    radial = np.linalg.norm(mug[:, :2], axis=1)
    body_r = float(np.percentile(radial[mug[:, 0] < 0], 90))
    handle = mug[(mug[:, 0] > body_r + 0.006) & (np.abs(mug[:, 1]) < 0.01)]
    z_mid = float(np.median(handle[:, 2]))
    band = handle[np.abs(handle[:, 2] - z_mid) < 0.008]
    inner = float(band[:, 0].min())
    return np.array([(body_r + inner) / 2, 0.0, z_mid])


def child_pose_at_rest(
    task: str, child: ShapeModel, parent: ShapeModel
) -> tuple[np.ndarray, np.ndarray]:
    """The demonstrated child pose in the parent's frame and the pre-place offset (3,)."""
    cpts, ppts = child.instance_points(), parent.instance_points()
    if task == "mug_on_tree":
        centre, d = _branch(ppts)
        # hung as a mug hangs: the hole's axis along the branch, the handle up and the body
        # below it, clear of the post; lowered until the handle's outer arc rests on the branch
        horizontal = np.cross(d, [0.0, 0.0, 1.0])
        horizontal /= np.linalg.norm(horizontal)
        up = np.cross(horizontal, d)  # perpendicular to the branch, upwards
        rot = np.column_stack([up, d, np.cross(up, d)])  # mug x (handle) up, mug y along d
        hole = _hole(cpts)
        start = np.eye(4)
        start[:3, :3] = rot
        reach = float(np.linalg.norm(ppts[:, :2], axis=1).max())
        start[:3, 3] = centre + d * 0.15 * reach - rot @ hole
        pre_place = d * 0.08  # slide on along the branch
    elif task == "bowl_on_mug":
        start = _translation([0.0, 0.0, ppts[:, 2].max() - cpts[:, 2].min() + 0.03])
        pre_place = np.array([0.0, 0.0, 0.06])
    elif task == "bottle_in_box":
        start = _translation([0.0, 0.0, ppts[:, 2].max() - cpts[:, 2].min() + 0.01])
        pre_place = np.array([0.0, 0.0, float(np.ptp(ppts[:, 2])) + 0.02])
    else:
        raise PlaceDemonstrationError(f"no bundled placement task {task!r}; known: {sorted(TASKS)}")
    drop = Contact(_surface(child, start), _surface(parent, np.eye(4))).travel_until_contact(DOWN)
    start[:3, 3] += DOWN * drop
    return start, pre_place


def build_bundled_placement(task: str, child: ShapeModel, parent: ShapeModel) -> PlaceDemonstration:
    pose, pre_place = child_pose_at_rest(task, child, parent)
    rod = None
    if task == "mug_on_tree":  # the handle hangs on branch 0: carried by the branch seen
        centre, direction = _branch(parent.instance_points())
        rod = rod_from_line(centre, direction, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    demo = record_placement(
        task,
        child.category,
        parent.category,
        child.instance_points() @ pose[:3, :3].T + pose[:3, 3],
        pose,
        np.ones(3),
        parent.instance_points(),
        np.eye(4),
        pre_place,
        np.zeros(child.num_components),
        np.zeros(parent.num_components),
        parent_rod=rod,
    )
    demo.metadata["source"] = "bundled"
    return demo


def load_bundled_placements() -> list[PlaceDemonstration]:
    """The bundled placement demonstrations (written by ``make zoo``)."""
    return [PlaceDemonstration.load(p) for p in sorted(PLACE_DEMO_DIR.glob("*.npz"))]
