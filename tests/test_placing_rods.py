"""Rods found in an upright parent's cloud (a mug tree's branches), the carrying of a
demonstration's contact from one rod to another, and the threading of a ring on a rod."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from warpgrasp.models.placing.demonstration import PlaceDemonstration, PlaceDemonstrationError
from warpgrasp.models.placing.predict import _on_seen_rod, predict_placement
from warpgrasp.models.placing.rods import (
    CLEARANCE_M,
    Rod,
    find_rods,
    rod_move,
    rod_touched,
    threading_offset,
)
from warpgrasp.models.shape.rotations import align_vectors, axis_angle
from warpgrasp.models.zoo import load_model
from warpgrasp.models.zoo.place_demos import _hole, load_bundled_placements

from .canonical_fits import canonical_fit

UP = np.array([0.0, 0.0, 1.0])
BRANCH_R = 0.0045


def _direction(azimuth_deg: float, rise_deg: float) -> np.ndarray:
    a, r = np.radians(azimuth_deg), np.radians(rise_deg)
    return np.array([np.cos(a) * np.cos(r), np.sin(a) * np.cos(r), np.sin(r)])


def _tree(branches: list[tuple[float, float, float]]) -> trimesh.Trimesh:
    """A mug tree: a base, a post 1 cm thick and 30 cm tall, and 10 cm branches 9 mm thick
    leaving the post's axis at (height m, azimuth deg, rise deg)."""
    parts = [
        trimesh.creation.cylinder(0.06, 0.015, transform=trimesh.transformations.translation_matrix([0, 0, 0.0075])),
        trimesh.creation.cylinder(0.01, 0.3, transform=trimesh.transformations.translation_matrix([0, 0, 0.15])),
    ]  # fmt: skip
    for height, azimuth, rise in branches:
        d = _direction(azimuth, rise)
        start = np.array([0.0, 0.0, height])
        parts.append(trimesh.creation.cylinder(BRANCH_R, segment=[start, start + 0.1 * d]))
    return trimesh.util.concatenate(parts)


def _cloud(mesh: trimesh.Trimesh, count: int, camera: np.ndarray | None = None) -> np.ndarray:
    """Surface points, 1 mm noise; with ``camera`` (3,), only those facing it (a partial view)."""
    rng = np.random.default_rng(0)
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=1)
    pts = np.asarray(pts)
    if camera is not None:
        facing = np.einsum("ij,ij->i", mesh.face_normals[face], camera - pts) > 0
        pts = pts[facing]
    return pts + rng.normal(scale=0.001, size=pts.shape)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(
        np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    )


BRANCHES = [(0.2, 0.0, 30.0), (0.25, 120.0, 15.0), (0.17, -110.0, 40.0)]


@pytest.mark.parametrize("view", ["full", "partial"])
def test_the_branches_of_a_tree_are_found_with_their_directions(view):
    camera = None if view == "full" else np.array([0.6, 0.2, 0.6])
    rods = find_rods(_cloud(_tree(BRANCHES), 20000, camera), UP)
    assert len(rods) == len(BRANCHES)
    for height, azimuth, rise in BRANCHES:
        want = _direction(azimuth, rise)
        rod = min(rods, key=lambda r: _angle_deg(r.direction, want))
        # measured (full / partial view): 0.1-0.7 / 0.4-1.0 degrees; roots 0.3-1.1 / 3.2-8.1 mm
        # from where the branch leaves the post's axis (a post seen from one side); lengths
        # 101-103 / 95-106 mm for 100 mm and the cap; 90% of the points 5.1-5.9 mm from the
        # axis of a 4.5 mm branch with 1 mm noise
        assert _angle_deg(rod.direction, want) < 3.0
        assert np.linalg.norm(rod.root - [0, 0, height]) < 0.02
        assert 0.085 < rod.length_m < 0.115
        assert 0.0035 < rod.radius_m < 0.009


def test_a_branch_seen_from_one_side_has_its_axis_behind_the_points_seen():
    """A camera sees a branch's near half, whose points' line runs in front of the axis; told
    where the camera was, find_rods puts the axis behind them (measured at mid-length, on a
    4.5 mm branch with 1 mm noise: 2.8-3.0 mm off the true axis without, 0.9-1.3 with)."""
    camera = np.array([0.6, 0.2, 0.6])
    cloud = _cloud(_tree(BRANCHES), 20000, camera)

    def off_axis_mm(rods: list[Rod]) -> list[float]:
        out = []
        for height, azimuth, rise in BRANCHES:
            true = Rod(np.array([0.0, 0.0, height]), _direction(azimuth, rise), 0.1)
            rod = min(rods, key=lambda r: _angle_deg(r.direction, true.direction))
            middle = rod.root + 0.05 * rod.direction
            out.append(1000 * float(true.distance(middle[None])[0]))
        return out

    seen, behind = find_rods(cloud, UP), find_rods(cloud, UP, camera)
    assert len(behind) == len(BRANCHES)
    assert min(off_axis_mm(seen)) > 2.0
    assert max(off_axis_mm(behind)) < 2.0
    # the same rods otherwise: directions and the spread measured from the points
    by_height = [sorted(rods, key=lambda r: r.root[2]) for rods in (seen, behind)]
    for a, b in zip(*by_height, strict=True):
        assert _angle_deg(a.direction, b.direction) < 1e-6 and a.radius_m == b.radius_m


def test_two_branches_leaving_the_post_at_one_height_are_two_rods():
    branches = [(0.22, 0.0, 20.0), (0.22, 45.0, 20.0)]
    rods = find_rods(_cloud(_tree(branches), 20000), UP)
    assert len(rods) == 2
    for _, azimuth, rise in branches:
        # measured 0.5-0.6 degrees
        assert min(_angle_deg(r.direction, _direction(azimuth, rise)) for r in rods) < 2.0


def test_a_post_alone_has_no_rods():
    assert find_rods(_cloud(_tree([]), 20000), UP) == []
    assert find_rods(np.zeros((3, 3)), UP) == []


def test_contact_is_carried_to_the_same_place_on_another_rod():
    demo = Rod(np.array([0.0, 0.0, 0.2]), _direction(0.0, 10.0), 0.1)
    seen = Rod(np.array([0.3, 0.1, 0.25]), _direction(135.0, 35.0), 0.08)
    # contact points along the demo rod 2-6 cm out, and one 1 cm under it at 4 cm
    along = np.linspace(0.02, 0.06, 9)
    below = np.cross(demo.direction, np.cross(UP, demo.direction))  # up, across the rod
    below /= -np.linalg.norm(below)
    contact = np.vstack(
        [
            demo.root + along[:, None] * demo.direction,
            demo.root + 0.04 * demo.direction + 0.01 * below,
        ]
    )
    move = rod_move(contact, demo, UP, seen, UP)
    moved = contact @ move[:3, :3].T + move[:3, 3]
    assert np.allclose(seen.distance(moved[:-1]), 0.0, atol=1e-9)
    assert np.allclose(seen.along(moved[:-1]), along, atol=1e-9)
    assert seen.distance(moved[-1:])[0] == pytest.approx(0.01)
    assert (moved[-1] - (seen.root + 0.04 * seen.direction))[2] < -0.008  # still under it
    # a shorter seen rod: the contact's middle stays a centimetre short of the tip
    short = Rod(seen.root, seen.direction, 0.03)
    moved = contact @ rod_move(contact, demo, UP, short, UP)[:3, :3].T
    moved += rod_move(contact, demo, UP, short, UP)[:3, 3]
    assert short.along(moved[4:5])[0] == pytest.approx(0.02)


def _ring(centre: np.ndarray, axis: np.ndarray, inner_r: float = 0.009) -> np.ndarray:
    """Points on a ring (a handle's hole of radius ``inner_r``) around ``axis`` at ``centre``."""
    ring = trimesh.creation.torus(inner_r + 0.003, 0.003)  # about z
    ring.vertices = ring.vertices @ align_vectors(UP, axis).T + centre
    return np.asarray(trimesh.sample.sample_surface(ring, 3000, seed=0)[0])


def test_a_ring_off_centre_is_threaded_with_room_for_the_rod():
    rod = Rod(np.array([0.0, 0.0, 0.2]), _direction(30.0, 20.0), 0.1, BRANCH_R)
    at = rod.root + 0.05 * rod.direction
    across = np.cross(rod.direction, UP)
    across /= np.linalg.norm(across)
    ring = _ring(at + 0.006 * across, rod.direction)  # the rod 3 mm from the ring's inside
    assert rod.distance(ring).min() < BRANCH_R
    offset = threading_offset(ring, rod)
    assert abs(offset @ rod.direction) < 1e-9  # across the rod only
    assert rod.distance(ring + offset).min() >= BRANCH_R + CLEARANCE_M - 0.0005
    # the rod through the middle of the hole (the most room), not just clear of its side:
    # 6 mm across, to within the 1 mm grid
    assert rod.distance((at + 0.006 * across + offset)[None])[0] < 0.0011


def test_a_ring_away_from_the_rod_is_left_where_it_is():
    rod = Rod(np.array([0.0, 0.0, 0.2]), _direction(30.0, 20.0), 0.1, BRANCH_R)
    far = _ring(rod.root + 0.05 * rod.direction + [0.0, 0.0, -0.05], rod.direction)
    assert np.allclose(threading_offset(far, rod), 0.0, atol=1e-12)  # out of reach
    centred = _ring(rod.root + 0.05 * rod.direction, rod.direction)
    assert np.allclose(threading_offset(centred, rod), 0.0, atol=1e-12)  # room already


def test_a_ring_beside_the_rod_is_moved_onto_it():
    rod = Rod(np.array([0.0, 0.0, 0.2]), _direction(30.0, 20.0), 0.1, BRANCH_R)
    across = np.cross(rod.direction, UP)
    across /= np.linalg.norm(across)
    centre = rod.root + 0.05 * rod.direction + 0.017 * across  # the rod outside the ring
    ring = _ring(centre, rod.direction)
    offset = threading_offset(ring, rod)
    assert rod.distance((centre + offset)[None])[0] < 0.009 - BRANCH_R - CLEARANCE_M + 0.0005
    assert rod.distance(ring + offset).min() >= BRANCH_R + CLEARANCE_M - 0.0005


def test_the_rod_a_contact_lies_on():
    rods = [Rod(np.zeros(3), _direction(0, 0), 0.1), Rod(np.zeros(3), _direction(90, 0), 0.1)]
    on_second = np.stack([np.zeros(10), np.linspace(0.02, 0.08, 10), np.zeros(10)], 1)
    assert rod_touched(rods, on_second) is rods[1]
    assert rod_touched(rods, on_second, least=11) is None
    beyond = on_second + np.array([0.0, 0.2, 0.0])  # on the second's line, past its tip
    assert rod_touched(rods, beyond) is None


def test_the_bundled_mug_tree_demonstration_hangs_the_mug_on_a_branch(tmp_path):
    demo = next(d for d in load_bundled_placements() if d.name == "mug_on_tree")
    rod = demo.rod
    assert rod is not None and rod.direction[0] > 0.9  # branch 0, along +x
    on = rod.distance(demo.parent_points) < 0.015
    assert on.sum() >= 0.2 * demo.num_points
    back = PlaceDemonstration.load(demo.save(tmp_path / "d.npz"))
    assert np.array_equal(back.parent_rod, demo.parent_rod)
    assert np.array_equal(back.parent_points, demo.parent_points)
    for other in load_bundled_placements():
        assert other.name == "mug_on_tree" or other.rod is None
    demo.parent_rod = np.zeros((2, 2))
    with pytest.raises(PlaceDemonstrationError, match="parent_rod"):
        PlaceDemonstration.load(demo.save(tmp_path / "bad.npz"))


def test_a_demonstration_on_a_branch_is_carried_to_the_branch_seen():
    demo = next(d for d in load_bundled_placements() if d.name == "mug_on_tree")
    yaw = np.radians(70.0)
    pose = np.eye(4)
    pose[:3, :3] = axis_angle(UP, yaw)
    pose[:3, 3] = [0.1, -0.2, 0.0]
    # the tree seen: branch 0 where the fit puts the demonstration's branch, turned 25 degrees
    # (the fit's yaw is off), and another branch across the post
    branches = [(0.2, 70.0 + 25.0, 25.0), (0.24, 70.0 + 180.0, 20.0)]
    tree = _tree(branches)
    tree.apply_translation(pose[:3, 3])
    fit = SimpleNamespace(
        pose=pose, mode="upright", completed=np.zeros((demo.parent_indices.max() + 1, 3))
    )
    anchor = _on_seen_rod(demo, fit, _cloud(tree, 20000))
    assert anchor is not None
    assert _angle_deg(anchor.rod.direction, _direction(95.0, 25.0)) < 4.0
    carried = anchor.parent_points[anchor.demo.parent_indices]
    assert np.median(anchor.rod.distance(carried)) < 0.012  # as close as on the demo's branch
    assert anchor.demo.num_points < demo.num_points  # the pairs on the branch only
    assert (
        _on_seen_rod(demo, SimpleNamespace(**{**vars(fit), "mode": "so3"}), _cloud(tree, 2000))
        is None
    )
    assert _on_seen_rod(demo, fit, None) is None


@pytest.mark.parametrize("rise_deg", [15.0, 40.0])
def test_a_mug_is_hung_along_the_branch_seen_whatever_its_rise(rise_deg):
    """The bundled demonstration's branch rises 12 degrees, procedural ones 15-45: a mug kept
    at the demonstrated attitude about the vertical went onto rods 4-34 degrees across its
    hole (20 held-out trees, clean clouds, SYNTHETIC) and fell off or jammed; carried with the
    seen rod, its hole's axis lies along the branch and the branch passes through the hole."""
    demo = next(d for d in load_bundled_placements() if d.name == "mug_on_tree")
    tree = _tree([(0.22, 0.0, rise_deg), (0.17, 150.0, 25.0)])
    parent = canonical_fit("mug_tree", np.eye(4))
    child_pose = np.eye(4)
    child_pose[:3, :3] = axis_angle(UP, 2.0)
    child_pose[:3, 3] = [0.3, 0.1, 0.05]
    child = canonical_fit("mug", child_pose)
    placed = predict_placement(demo, child, parent, parent_observed=_cloud(tree, 20000))
    branch = Rod(np.array([0.0, 0.0, 0.22]), _direction(0.0, rise_deg), 0.1, BRANCH_R)
    hole_axis = placed.pose[:3, 1]  # the demonstration threads the mug's y axis on the branch
    # measured 0.1 and 0.4 degrees (kept at the demonstrated attitude: 3.3 and 28), the
    # hole's middle 4.6 and 4.7 mm from the branch's axis (19 mm at 40 degrees before)
    angle = min(_angle_deg(hole_axis, branch.direction), _angle_deg(-hole_axis, branch.direction))
    assert angle < 1.5
    hole = placed.pose[:3, :3] @ _hole(load_model("mug").instance_points()) + placed.pose[:3, 3]
    assert branch.distance(hole[None])[0] < 0.010
    assert 0.01 < branch.along(hole[None])[0] < 0.1


@pytest.mark.slow
def test_what_is_attached_to_the_tree_joins_its_cloud_and_a_neighbour_does_not():
    """attached_parts (the placement's rod cloud): a tree whose mask lost the outer half of
    its branch (as the segmenter loses thin parts) gets it back through the 3-D surface it is
    attached by; the mug standing beside the tree, the table and the background stay out."""
    from warpgrasp import synthetic
    from warpgrasp.models.shape.procedural import generate
    from warpgrasp.pipelines.placement import attached_parts
    from warpgrasp.pipelines.segmentation.surface import organised_points

    rng = np.random.default_rng(3)
    tree = synthetic.SceneObject("mug_tree", _tree([(0.2, 90.0, 25.0)]), np.eye(4))
    mug_mesh = generate("mug", 11)
    # against the tree's post (its base sunk into the tree's): joined to the tree in 3-D, but
    # an object of its own
    mug_mesh.apply_translation([0.01 - mug_mesh.bounds[0, 0], 0.0, -mug_mesh.bounds[0, 2]])
    mug = synthetic.SceneObject("mug", mug_mesh, np.eye(4))
    camera = synthetic.orbit_camera(np.array([0.05, 0.0]), 0.9, 50.0, 0.0)
    scene = synthetic.render([tree, mug], synthetic.D435_640, camera, rng, method="raycast")
    frame = scene.frame
    pts = organised_points(frame.depth_m, frame.camera)
    world = np.nan_to_num(pts) @ camera[:3, :3].T + camera[:3, 3]
    whole = scene.masks == 0
    # the branch's outer half (more than 5 cm from the post's axis) cut from the tree's mask
    outer = whole & (np.linalg.norm(world[..., :2], axis=-1) > 0.05) & (world[..., 2] > 0.1)
    assert outer.sum() > 50
    valid = np.isfinite(pts[..., 2])
    # the table z = 0 in the camera's frame: height = up · x + offset
    up, offset = camera[2, :3], float(camera[2, 3])
    grown = attached_parts(frame, whole & ~outer, [scene.masks == 1], up, offset)
    assert (grown & outer & valid).sum() >= 0.9 * (outer & valid).sum()
    assert not (grown & (scene.masks == 1)).any()  # the mug: another object on the table
    # nothing of the table or the background: at most the few edge pixels the tree's own
    # mask leaves out (its silhouette fattened by the sensor)
    assert (grown & (scene.masks < 0)).sum() < 0.05 * whole.sum()


def _hung_on_branch_zero(mug: trimesh.Trimesh, tree: trimesh.Trimesh) -> np.ndarray:
    """Where a mug (its own frame, handle +x) hangs on a tree's branch 0 (the tree's frame):
    as the bundled demonstration hangs it, lowered until it touches (4, 4)."""
    from warpgrasp.models.placing.contact import Contact, Surface
    from warpgrasp.models.zoo.place_demos import DOWN, _branch

    tree_pts = np.asarray(trimesh.sample.sample_surface(tree, 30000, seed=0)[0])
    centre, d = _branch(tree_pts)
    level = np.cross(d, UP)
    up = np.cross(level / np.linalg.norm(level), d)
    rot = np.column_stack([up, d, np.cross(up, d)])  # the handle up, its hole along the branch
    reach = float(np.linalg.norm(tree_pts[:, :2], axis=1).max())
    hole = _hole(np.asarray(trimesh.sample.sample_surface(mug, 30000, seed=0)[0]))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, centre + d * 0.15 * reach - rot @ hole
    hung = mug.copy().apply_transform(pose)
    drop = Contact(
        Surface.from_mesh(hung.vertices, hung.faces), Surface.from_mesh(tree.vertices, tree.faces)
    ).travel_until_contact(DOWN)
    pose[:3, 3] += DOWN * drop
    return pose


@pytest.mark.slow
def test_a_mug_hung_on_a_rendered_tree_is_recorded_on_the_branch_seen():
    """A user demonstration from a rendered frame of a procedural mug and tree standing apart,
    with the mug's true motion onto the tree's branch: the recording holds the branch seen
    (``on_rod``), so that it is carried to the branch seen on another tree. Before, the rod was
    the one most of the parent's points near the placed mug lay on, and the post and base
    there outnumber the branch (2,647 points, 361 on the branch: never 20%): no recording from
    a frame was ever on a rod."""
    from warpgrasp import synthetic
    from warpgrasp.pipelines.factory import build_pipeline, bundled_models
    from warpgrasp.pipelines.place_demonstrations import record_place_demonstration
    from warpgrasp.settings import Settings

    rng = np.random.default_rng(4)  # branch 0 in view (on seeds 6 and 8 it is not)
    tree, mug = synthetic.place_objects(["mug_tree", "mug"], rng, area=0.35)
    centre = (tree.pose[:2, 3] + mug.pose[:2, 3]) / 2
    camera = synthetic.orbit_camera(centre, 0.9, 50.0, rng.uniform(0, 2 * np.pi))
    scene = synthetic.render([tree, mug], synthetic.D435_640, camera, rng, method="raycast")
    own = lambda o: o.mesh.copy().apply_transform(np.linalg.inv(o.pose))  # noqa: E731
    hang = tree.pose @ _hung_on_branch_zero(own(mug), own(tree))  # the mug's frame -> world
    pipeline = build_pipeline(Settings(), bundled_models())
    demo = record_place_demonstration(
        pipeline, scene.frame, "mug", "mug_tree", "hung",
        motion=hang @ np.linalg.inv(mug.pose), world=True,
    )  # fmt: skip
    assert demo.metadata["on_rod"] is True
