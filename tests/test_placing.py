"""Placement by interaction warping: the demonstration file, its transfer to moved and resized
instances, the overlap check and refinement, and the bundled demonstrations."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial import cKDTree

from warpgrasp.models.placing.contact import (
    LIFT_TOLERANCE_M,
    NEAR_SURFACE_M,
    TOLERANCE_M,
    Contact,
    Surface,
    _dilated,
    _NearCells,
)
from warpgrasp.models.placing.demonstration import (
    PlaceDemonstration,
    PlaceDemonstrationError,
    record_placement,
    transfer_placement,
)
from warpgrasp.models.shape.rotations import axis_angle
from warpgrasp.models.zoo import load_model
from warpgrasp.models.zoo.place_demos import TASKS, child_pose_at_rest, load_bundled_placements


def _pose(rotation: np.ndarray, position) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def _box_surface(extents, centre, count=20000) -> Surface:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(centre)
    return Surface.from_mesh(mesh.vertices, mesh.faces, count)


@pytest.fixture(scope="module")
def mug_on_bowl_parts():
    """A bowl resting on a mug (the canonical shapes), recorded as a demonstration."""
    bowl, mug = load_model("bowl"), load_model("mug")
    pose, pre = child_pose_at_rest("bowl_on_mug", bowl, mug)
    demo = record_placement(
        "t", "bowl", "mug", bowl.instance_points() @ pose[:3, :3].T + pose[:3, 3], pose, np.ones(3),
        mug.instance_points(), np.eye(4), pre,
    )  # fmt: skip
    return bowl, mug, pose, demo


@pytest.mark.slow
def test_transfer_follows_the_parent_and_ignores_where_the_child_was(mug_on_bowl_parts):
    bowl, mug, demo_pose, demo = mug_on_bowl_parts
    rng = np.random.default_rng(0)
    for _ in range(3):
        parent_pose = _pose(axis_angle([0, 0, 1], rng.uniform(0, 6.3)), rng.uniform(-0.3, 0.3, 3))
        child_pose = _pose(
            axis_angle(rng.normal(size=3), rng.uniform(0, 3.1)), rng.uniform(-0.3, 0.3, 3)
        )
        pred = transfer_placement(
            demo, bowl.instance_points() @ child_pose[:3, :3].T + child_pose[:3, 3], child_pose,
            mug.instance_points() @ parent_pose[:3, :3].T + parent_pose[:3, 3], parent_pose,
        )  # fmt: skip
        want = parent_pose @ demo_pose
        assert np.abs(pred.pose - want).max() < 1e-6
        assert np.abs(pred.motion @ child_pose - want).max() < 1e-6
        assert pred.residual_m < 1e-6
        # the pre-place pose is 6 cm above the target, whatever the parent's yaw
        assert np.allclose(pred.pre_place[:3, 3] - pred.pose[:3, 3], [0, 0, 0.06], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("size", [0.8, 1.3])
def test_a_resized_child_is_refined_to_rest_on_the_parent(mug_on_bowl_parts, size):
    """Metric offsets leave a resized bowl off where it would rest on the mug's rim (measured:
    7 mm above at 0.8x, 4.6 mm into it at 1.3x); after the refinement it is out of the rim and
    at most a centimetre above it."""
    bowl, mug, _, demo = mug_on_bowl_parts
    verts, faces = bowl.instance_mesh()
    child = bowl.instance_points() * size  # the same bowl resized, at the origin
    pred = transfer_placement(demo, child, np.eye(4), mug.instance_points(), np.eye(4))
    at = lambda pose: Surface.from_mesh(verts * size @ pose[:3, :3].T + pose[:3, 3], faces, 20000)  # noqa: E731
    parent = Surface.from_mesh(*mug.instance_mesh(), 20000)
    offset = Contact(at(pred.pose), parent).separate()
    refined = pred.pose.copy()
    refined[:3, 3] += offset
    after = Contact(at(refined), parent)
    assert after.penetration_m() <= TOLERANCE_M
    assert after.travel_until_contact(np.array([0, 0, -1.0])) < 0.012
    assert np.linalg.norm(offset) < 0.01


def test_file_round_trip_and_bad_files(tmp_path, mug_on_bowl_parts):
    demo = mug_on_bowl_parts[3]
    path = demo.save(tmp_path / "d.npz")
    back = PlaceDemonstration.load(path)
    assert (back.name, back.child, back.parent) == ("t", "bowl", "mug")
    assert np.array_equal(back.parent_indices, demo.parent_indices)
    assert np.allclose(back.child_offsets, demo.child_offsets)
    assert not list(tmp_path.glob("*.partial"))
    with pytest.raises(PlaceDemonstrationError, match="not found"):
        PlaceDemonstration.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PlaceDemonstrationError, match="not a readable"):
        PlaceDemonstration.load(tmp_path / "junk.npz")
    arrays = dict(np.load(path))
    arrays["child_offsets"] = arrays["child_offsets"][:, :3]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(PlaceDemonstrationError, match="child_offsets"):
        PlaceDemonstration.load(tmp_path / "bad.npz")
    arrays = dict(np.load(path))
    del arrays["parent_indices"]
    np.savez(tmp_path / "bad2.npz", **arrays)
    with pytest.raises(PlaceDemonstrationError, match="missing"):
        PlaceDemonstration.load(tmp_path / "bad2.npz")


def test_recording_needs_the_child_on_the_parent():
    bowl, mug = load_model("bowl"), load_model("mug")
    far = _pose(np.eye(3), [0.5, 0.0, 0.0])
    with pytest.raises(PlaceDemonstrationError, match="within 3 cm"):
        record_placement(
            "t", "bowl", "mug", bowl.instance_points() + far[:3, 3], far, np.ones(3),
            mug.instance_points(), np.eye(4), np.zeros(3),
        )  # fmt: skip


def test_overlap_depth_and_separation():
    floor = _box_surface([0.3, 0.3, 0.0015], [0, 0, 0])  # a 1.5 mm tray floor
    # a block 3 mm above it is outside, though the floor's far side is about as near as its top
    above = Contact(_box_surface([0.05, 0.05, 0.05], [0, 0, 0.00075 + 0.003 + 0.025]), floor)
    assert above.penetration_m() == 0.0
    block = _box_surface([0.05, 0.05, 0.05], [0, 0, 0.03])
    slab = _box_surface([0.2, 0.2, 0.02], [0, 0, 0.0])  # top at 10 mm: 5 mm into the block
    contact = Contact(block, slab)
    assert 0.003 < contact.penetration_m() < 0.0065
    offset = contact.separate()
    assert offset[2] > 0.003 and np.abs(offset[:2]).max() < 0.002  # straight up, about 5 mm
    assert contact.penetration_m(offset) <= TOLERANCE_M
    # a block sunk into a slab's edge: the least way out goes sideways (it is 5 mm in across,
    # 15 mm down; measured 4 mm across and 4 up); along the up axis alone it is lifted out,
    # and not farther than asked
    corner = Contact(_box_surface([0.05, 0.05, 0.05], [0.12, 0, 0.02]), slab)
    assert np.abs(corner.separate()[:2]).max() > 0.003
    up = corner.separate(along=np.array([0.0, 0.0, 2.0]))
    assert np.abs(up[:2]).max() == 0.0 and 0.0125 < up[2] < 0.0175
    assert corner.penetration_m(up) <= TOLERANCE_M
    assert corner.separate(along=np.array([0.0, 0.0, 1.0]), longest_m=0.005)[2] == 0.005
    # resting: it can be lowered by the gap and no further
    lifted = Contact(_box_surface([0.05, 0.05, 0.05], [0, 0, 0.045]), slab)
    assert abs(lifted.travel_until_contact(np.array([0, 0, -1.0])) - 0.01) < 0.0015


@settings(max_examples=20, deadline=None)
@given(st.floats(0.002, 0.025), st.floats(-0.3, 0.3))
def test_a_lift_out_of_an_overlap_is_the_least_one(sunk, tilt):
    """The lift along an axis clears the overlap and is the least that does, to
    LIFT_TOLERANCE_M, wherever the search starts from (a tilted lift: its guess is off)."""
    slab = _box_surface([0.2, 0.2, 0.02], [0, 0, 0.0])  # top at 10 mm
    contact = Contact(_box_surface([0.05, 0.05, 0.05], [0, 0, 0.035 - sunk]), slab)
    along = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    lift = contact.separate(along=along, longest_m=0.04)
    length = float(np.linalg.norm(lift))
    assert 0.0 < length < 0.04
    assert contact.penetration_m(lift) <= TOLERANCE_M
    shorter = along * (length - LIFT_TOLERANCE_M - 1e-4)
    assert contact.penetration_m(shorter) > TOLERANCE_M


@pytest.mark.parametrize("task", sorted(TASKS))
def test_bundled_demonstrations_fit_their_models(task):
    demos = {d.name: d for d in load_bundled_placements()}
    demo = demos[task]
    child, parent = TASKS[task]
    assert (demo.child, demo.parent) == (child, parent)
    assert demo.child_neighbours.max() < load_model(child).num_points
    assert demo.parent_indices.max() < load_model(parent).num_points
    assert 20 <= demo.num_points <= 100


def _bowl_on_mug_at(bowl, mug, shift, name: str, latent=None) -> PlaceDemonstration:
    """A bowl of ``latent`` resting on the canonical mug, moved by ``shift`` (x, y, z) from
    where it rests centred, recorded as a demonstration."""
    pose, pre = child_pose_at_rest("bowl_on_mug", bowl, mug)
    pose[:3, 3] += shift
    points = bowl.instance_points(latent)
    return record_placement(
        name, "bowl", "mug", points @ pose[:3, :3].T + pose[:3, 3], pose, np.ones(3),
        mug.instance_points(), np.eye(4), pre,
        np.zeros(bowl.num_components) if latent is None else latent, np.zeros(mug.num_components),
    )  # fmt: skip


@pytest.mark.slow
def test_of_several_demonstrations_the_one_that_predicts_the_others_is_chosen():
    """Four demonstrations of a bowl on a mug: three centred within 2 mm (two bowl shapes),
    one 3 cm off to the side. The odd one predicts every other 3 cm off; each centred one
    predicts the odd one badly and the others better, and the median over the others keeps
    it low: the odd one is never the one chosen. Named, it is still used."""
    from warpgrasp.models.placing.selection import cross_prediction_errors, demonstrated_objects
    from warpgrasp.pipelines.placement import choose_demonstration
    from warpgrasp.pipelines.shape import ShapeStage

    bowl, mug = load_model("bowl"), load_model("mug")
    wider = np.zeros(bowl.num_components)
    wider[0] = 1.5 * np.sqrt(bowl.explained_variance[0])  # another bowl: 1.5 sd along the first
    demos = [
        _bowl_on_mug_at(bowl, mug, [0.03, 0.0, 0.0], "odd"),
        _bowl_on_mug_at(bowl, mug, [0.0, 0.0, 0.0], "centred"),
        _bowl_on_mug_at(bowl, mug, [0.0, 0.002, 0.0], "centred_too", wider),
        _bowl_on_mug_at(bowl, mug, [-0.002, 0.0, 0.001], "centred_as_well"),
    ]
    # a demonstration rebuilds its own objects from what it stores
    placed, parent = demonstrated_objects(demos[1], bowl, mug)
    pose, _ = child_pose_at_rest("bowl_on_mug", bowl, mug)
    assert np.abs(placed - (bowl.instance_points() @ pose[:3, :3].T + pose[:3, 3])).max() < 1e-9
    assert np.abs(parent - mug.instance_points()).max() < 1e-12
    errors = cross_prediction_errors(demos, bowl, mug)
    # measured: 14.5 mm for the odd one, 6.5-7.6 mm for the others (the wider bowl, carried by
    # metric offsets, is put 12.5 mm from where it was shown)
    assert errors[0] > 0.01 > max(errors[1:]), errors
    shapes = ShapeStage({"bowl": bowl, "mug": mug})
    assert choose_demonstration(demos, "bowl", "mug", None, shapes).name != "odd"
    assert choose_demonstration(demos, "bowl", "mug", "odd", shapes).name == "odd"
    assert cross_prediction_errors(demos[:1], bowl, mug).tolist() == [0.0]


def test_the_placement_store_keeps_files_apart_from_grasp_demonstrations(
    tmp_path, mug_on_bowl_parts
):
    from warpgrasp.pipelines.demonstrations import DemonstrationStore
    from warpgrasp.pipelines.place_demonstrations import placement_store

    store = placement_store(tmp_path)
    demo = mug_on_bowl_parts[3]
    demo.name = "mine"
    assert store.save(demo) == tmp_path / "placements" / "mine.npz"
    (tmp_path / "placements" / "broken.npz").write_bytes(b"junk")  # skipped, not fatal
    assert [d.name for d in store.list()] == ["mine"]
    assert DemonstrationStore(tmp_path).list() == []  # not a grasp demonstration
    with pytest.raises(PlaceDemonstrationError, match="letters, digits"):
        store.check_name("../up")
    assert store.delete("mine") and not store.delete("mine")


def test_an_upright_transfer_keeps_the_demonstrated_attitude():
    """kabsch_about finds the turn and the translation exactly where the target is the source
    at the attitude turned about the axis; where the target is tilted as well (a parent's
    fit bent), it still turns the source only about the axis, which a free Kabsch does not."""
    from warpgrasp.models.grasping.kabsch import kabsch
    from warpgrasp.models.placing.demonstration import kabsch_about

    rng = np.random.default_rng(0)
    source = rng.normal(scale=0.05, size=(60, 3))
    attitude = axis_angle([1.0, 0.3, 0.0], 0.4)
    up = np.array([0.0, 0.0, 1.0])
    want = _pose(axis_angle(up, 1.1) @ attitude, [0.1, -0.2, 0.3])
    target = source @ want[:3, :3].T + want[:3, 3]
    assert np.abs(kabsch_about(source, target, attitude, up) - want).max() < 1e-9
    tilt = axis_angle([0.0, 1.0, 0.0], np.deg2rad(20))
    tilted = (target - want[:3, 3]) @ tilt.T + want[:3, 3]
    kept = kabsch_about(source, tilted, attitude, up)[:3, :3]
    free = kabsch(source, tilted)[:3, :3]

    def tilt_deg(rot):  # the angle between where the attitude's vertical ends up and up
        return np.degrees(np.arccos(np.clip((rot @ attitude.T @ up) @ up, -1, 1)))

    assert tilt_deg(kept) < 1e-6 and tilt_deg(free) > 15


@pytest.mark.slow
def test_a_child_demonstrated_on_the_parents_axis_goes_onto_the_new_parents_axis():
    """The bundled bowl on mug: on other shapes of both (latents drawn from the models' own
    spread) the fit of the virtual points alone leaves the bowl off the mug's axis (measured
    0.8-3.2 mm here, 7-14 mm on rendered frames, where such bowls slid off the rim); carried as
    demonstrated, it is back on the axis at the fitted height. A demonstration off the axis
    keeps its offset."""
    bowl, mug = load_model("bowl"), load_model("mug")
    demo = next(d for d in load_bundled_placements() if d.name == "bowl_on_mug")
    rng = np.random.default_rng(1)
    parent_pose = _pose(axis_angle([0, 0, 1], 0.7), [0.1, -0.2, 0.5])
    for _ in range(4):
        zb = rng.normal(size=bowl.num_components) * np.sqrt(bowl.explained_variance)
        zm = rng.normal(size=mug.num_components) * np.sqrt(mug.explained_variance)
        parent = mug.instance_points(zm) @ parent_pose[:3, :3].T + parent_pose[:3, 3]
        pred = transfer_placement(
            demo, bowl.instance_points(zb), np.eye(4), parent, parent_pose, upright=True
        )
        local = np.linalg.inv(parent_pose) @ pred.pose  # the bowl in the mug's frame
        assert np.linalg.norm(local[:2, 3]) < 1e-6
        assert abs(local[2, 3] - demo.child_in_parent[2, 3]) < 0.03  # at a fitted height
    pose, pre = child_pose_at_rest("bowl_on_mug", bowl, mug)
    pose[:3, 3] += [0.02, 0.0, 0.0]  # recorded 2 cm off the axis
    aside = record_placement(
        "aside", "bowl", "mug", bowl.instance_points() @ pose[:3, :3].T + pose[:3, 3], pose,
        np.ones(3), mug.instance_points(), np.eye(4), pre,
    )  # fmt: skip
    pred = transfer_placement(
        aside, bowl.instance_points(zb), np.eye(4), mug.instance_points(zm), np.eye(4), True
    )
    assert 0.015 < np.linalg.norm(pred.pose[:2, 3]) < 0.025


def test_surface_samples_are_trimeshs_draw_on_the_warped_mesh():
    """Surface.from_mesh samples on the arrays as trimesh.sample.sample_surface does (the same
    seed gives the same points), with each point's face normal."""
    mesh = trimesh.Trimesh(*load_model("mug").instance_mesh(), process=False)
    ours = Surface.from_mesh(mesh.vertices, mesh.faces, 3000, seed=7)
    points, face = trimesh.sample.sample_surface(mesh, 3000, seed=7)
    np.testing.assert_allclose(ours.points, points, atol=1e-12)
    np.testing.assert_allclose(ours.normals, mesh.face_normals[face], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(0.001, 0.2),  # the surface's size, metres
)
def test_the_near_cells_never_drop_a_point_within_reach_of_the_surface(seed, size):
    """The first cut of the depth test keeps every point within NEAR_SURFACE_M of a surface
    point (the depths are then exact), and drops points far off."""
    rng = np.random.default_rng(seed)
    surface = rng.normal(size=(300, 3)) * size
    probes = (
        surface[rng.integers(0, 300, 2000)] + rng.uniform(-1, 1, (2000, 3)) * 4 * NEAR_SURFACE_M
    )
    nearest = cKDTree(surface).query(probes)[0]
    kept = np.zeros(len(probes), bool)
    kept[_NearCells(surface)(probes)] = True
    assert kept[nearest <= NEAR_SURFACE_M].all()
    assert not kept[nearest > 2 * np.sqrt(3) * NEAR_SURFACE_M].any()  # at most a cell's reach


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.tuples(*[st.integers(1, 12)] * 3), st.floats(0.0, 0.6))
def test_the_near_cells_dilation_is_scipys_with_the_cube(seed, shape, share):
    grid = np.random.default_rng(seed).random(shape) < share
    expected = ndimage.binary_dilation(grid, np.ones((3, 3, 3), bool))
    np.testing.assert_array_equal(_dilated(grid), expected)


# a seed, how deep the block starts in the slab (m) and a reach (m: of a sweep, or a contact)
_SUNK_BLOCKS_AND_REACHES = given(
    st.integers(0, 2**31 - 1), st.floats(0.0, 0.04), st.floats(0.005, 0.04)
)


def _block_sunk_in_a_slab(seed: int, sunk: float) -> tuple[np.random.Generator, Surface, Surface]:
    """A block sunk ``sunk`` metres into a slab's top somewhere over it, and the draw's rng."""
    rng = np.random.default_rng(seed)
    slab = _box_surface([0.2, 0.2, 0.02], [0, 0, 0.0])
    block = _box_surface([0.05, 0.08, 0.04], [*rng.uniform(-0.1, 0.1, 2), 0.03 - sunk])
    return rng, block, slab


@settings(max_examples=30, deadline=None)
@_SUNK_BLOCKS_AND_REACHES
def test_a_sweeps_depth_checks_on_the_points_in_its_reach_are_the_whole_surfaces(seed, sunk, reach):
    """Along a sweep, only the points in reach of the other's box are judged: at every offset
    up to the reach, the same penetration as both whole surfaces give."""
    rng, block, slab = _block_sunk_in_a_slab(seed, sunk)
    contact = Contact(block, slab)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    start = rng.uniform(-0.005, 0.005, 3)
    sweep = contact._in_reach(start, reach)
    for d in rng.uniform(0.0, reach, 5):
        offset = start + direction * d
        whole = contact._penetration_of(offset, slice(None), slice(None))
        assert contact._penetration_of(offset, *sweep) == whole == contact.penetration_m(offset)


@settings(max_examples=30, deadline=None)
@_SUNK_BLOCKS_AND_REACHES
def test_a_contact_kept_to_its_reach_judges_as_the_whole_surfaces(seed, sunk, reach):
    """A contact built with ``reach_m`` keeps only the points that can meet within it: at
    every offset up to the reach, the same penetration and the same lift as the whole surfaces
    give; past it, an error that says so."""
    rng, block, slab = _block_sunk_in_a_slab(seed, sunk)
    whole, kept = Contact(block, slab), Contact(block, slab, reach_m=reach)
    assert len(kept.parent.points) < len(whole.parent.points)  # the slab's far part is gone
    for _ in range(5):
        offset = rng.normal(size=3)
        offset *= rng.uniform(0.0, reach) / np.linalg.norm(offset)
        assert kept.penetration_m(offset) == whole.penetration_m(offset)
    up = np.array([0.0, 0.0, 1.0])
    assert np.array_equal(
        kept.separate(along=up, longest_m=reach), whole.separate(along=up, longest_m=reach)
    )
    with pytest.raises(ValueError, match="past this contact's reach"):
        kept.penetration_m(np.array([0.0, 0.0, reach * 1.01 + 1e-6]))
    # the free separation stays within the reach (sunk deeper than it: not all the way out)
    assert np.linalg.norm(kept.separate()) <= reach + 1e-9


@settings(max_examples=30, deadline=None)
@_SUNK_BLOCKS_AND_REACHES
def test_a_contact_kept_to_a_sweep_along_an_axis_judges_as_the_whole_surfaces(seed, sunk, reach):
    """A contact built with ``reach_m`` and ``along`` keeps only the points that can meet as
    the child moves that way, up to the reach: at every such offset the same penetration and
    the same lift as the whole surfaces give, from fewer points than the reach all round
    keeps; an offset off that line, or against it, is refused with an error that says so."""
    rng, block, slab = _block_sunk_in_a_slab(seed, sunk)
    axis = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.3, 0.3, 3)  # about up, off the grid
    axis /= np.linalg.norm(axis)
    whole = Contact(block, slab)
    round_ = Contact(block, slab, reach_m=reach)
    kept = Contact(block, slab, reach_m=reach, along=axis)
    assert len(kept.parent.points) < len(round_.parent.points)
    for d in [0.0, *rng.uniform(0.0, reach, 5), reach]:
        assert kept.penetration_m(axis * d) == whole.penetration_m(axis * d)
    assert np.array_equal(
        kept.separate(along=axis, longest_m=reach), whole.separate(along=axis, longest_m=reach)
    )
    with pytest.raises(ValueError, match="along"):
        kept.penetration_m(axis * reach / 2 + np.array([0.001, 0.0, 0.0]))
    with pytest.raises(ValueError, match="along"):
        kept.penetration_m(-axis * reach / 2)
    with pytest.raises(ValueError, match="along"):
        kept.separate(along=np.array([1.0, 0.0, 0.0]), longest_m=reach / 2)


def test_a_child_already_clear_is_not_moved():
    """Nothing to clear along the axis: no lift at all (the search would answer its first
    quarter-millimetre step)."""
    slab = _box_surface([0.2, 0.2, 0.02], [0, 0, 0.0])
    above = Contact(_box_surface([0.05, 0.05, 0.05], [0, 0, 0.04]), slab)
    assert np.array_equal(above.separate(along=np.array([0.0, 0.0, 1.0])), np.zeros(3))


def test_a_contact_of_objects_out_of_each_others_reach_is_empty_and_clear():
    """Two objects farther apart than the reach keep no points, and nothing overlaps."""
    block = _box_surface([0.05, 0.05, 0.05], [0, 0, 0])
    far = Contact(block, _box_surface([0.05, 0.05, 0.05], [0.5, 0, 0]), reach_m=0.03)
    assert len(far.child.points) == len(far.parent.points) == 0
    assert far.penetration_m(np.array([0.0, 0.0, 0.02])) == 0.0
    assert np.array_equal(far.separate(along=np.array([0.0, 0.0, 1.0])), np.zeros(3))


def test_a_bowl_put_on_a_mugs_axis_is_let_go_a_clearance_above_the_rim():
    """The refinement lifts a child on the parent's axis out of the overlap and then by
    RELEASE_CLEARANCE_M more (the fits are millimetres off where they touch): the fitted bowl
    then falls that far, to within a millimetre, before it touches the fitted mug."""
    from warpgrasp.models.placing.predict import RELEASE_CLEARANCE_M, predict_placement

    from .canonical_fits import canonical_fit as canonical

    demo = next(d for d in load_bundled_placements() if d.name == "bowl_on_mug")
    bowl = canonical("bowl", _pose(axis_angle([0, 0, 1], 1.0), [0.3, 0.1, 0.04]))
    mug = canonical("mug", _pose(axis_angle([0, 0, 1], 2.0), [-0.1, 0.05, 0.05]))
    refined = predict_placement(demo, bowl, mug)
    transfer = predict_placement(demo, bowl, mug, refine=False)
    lift = refined.pose[:3, 3] - transfer.pose[:3, 3]
    assert np.linalg.norm(lift[:2]) < 1e-9 and lift[2] >= RELEASE_CLEARANCE_M - 1e-9
    assert refined.penetration_m == 0.0
    verts = bowl.vertices @ refined.motion[:3, :3].T + refined.motion[:3, 3]
    contact = Contact(
        Surface.from_mesh(verts, bowl.faces, 20000),
        Surface.from_mesh(mug.vertices, mug.faces, 20000),
    )
    fall = contact.travel_until_contact(np.array([0.0, 0.0, -1.0]), step_m=0.002)
    assert abs(fall - RELEASE_CLEARANCE_M) < 0.001
