"""Grasps: Kabsch, demonstration files, transfer to new instances, collision rejection, and the
model-free fallback."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from warpgrasp.models.grasping.collision import below_plane, colliding_points
from warpgrasp.models.grasping.demonstration import (
    Demonstration,
    DemonstrationError,
    held_points,
    transfer,
)
from warpgrasp.models.grasping.gripper import (
    FRANKA_HAND,
    ROBOTIQ_2F85,
    Gripper,
    grasp_frame,
    points_in_box,
)
from warpgrasp.models.grasping.kabsch import kabsch
from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import fit_shape
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.shape.rotations import random_rotations
from warpgrasp.models.zoo import load_model
from warpgrasp.models.zoo.demos import build_bundled, load_bundled
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.grasp import GraspStage, geometric_grasps
from warpgrasp.pipelines.shape import ShapedObject


def test_kabsch_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    t = np.eye(4)
    t[:3, :3] = random_rotations(1, rng)[0]
    t[:3, 3] = [0.3, -0.2, 1.0]
    moved = pts @ t[:3, :3].T + t[:3, 3]
    np.testing.assert_allclose(kabsch(pts, moved), t, atol=1e-9)
    with pytest.raises(ValueError, match="kabsch needs"):
        kabsch(pts[:2], moved[:2])
    with pytest.raises(ValueError, match="kabsch needs"):  # a mutmut survivor: sizes differ
        kabsch(pts, moved[:40])


@pytest.mark.parametrize("seed", range(4))
def test_kabsch_never_returns_a_reflection_and_matches_scipy(seed: int) -> None:
    """Target = a mirror image of the source (plus noise), where the plain SVD answer is a
    reflection: Kabsch must return the best proper rotation, which is what scipy's
    ``Rotation.align_vectors`` (the reference) finds, weights included."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    src = rng.normal(size=(40, 3)) * [0.1, 0.05, 0.02]
    mirror = np.diag([1.0, 1.0, -1.0]) @ random_rotations(1, rng)[0]
    dst = src @ mirror.T + rng.normal(scale=1e-3, size=src.shape) + [0.2, 0.0, 0.5]
    w = rng.uniform(0.5, 2.0, len(src))
    t = kabsch(src, dst, w)
    r = t[:3, :3]
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    cs, cd = w @ src / w.sum(), w @ dst / w.sum()
    ref, _ = Rotation.align_vectors(dst - cd, src - cs, weights=w)
    np.testing.assert_allclose(r, ref.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(t[:3, 3], cd - r @ cs, atol=1e-9)


def test_gripper_json_round_trip_and_errors() -> None:
    g = Gripper.from_json(ROBOTIQ_2F85.to_json())
    assert g == ROBOTIQ_2F85
    with pytest.raises(ValueError, match="unknown keys"):
        Gripper.from_json({**FRANKA_HAND.to_json(), "colour": "red"})
    with pytest.raises(ValueError, match="stroke_m"):
        Gripper.from_json({**FRANKA_HAND.to_json(), "stroke_m": 5})
    boxes = ROBOTIQ_2F85.boxes(0.05)
    assert boxes["finger_left"].centre[0] < -0.025 < 0.025 < boxes["finger_right"].centre[0]
    assert (
        boxes["palm"].centre[2] < boxes["finger_left"].centre[2]
    )  # the palm is behind the fingers


def test_demonstration_files_round_trip_and_bad_ones(tmp_path: Path) -> None:
    demo = build_bundled(load_model("mug"))[0]
    path = demo.save(tmp_path / "d.npz")
    back = Demonstration.load(path)
    np.testing.assert_array_equal(back.canonical_indices, demo.canonical_indices)
    np.testing.assert_allclose(back.points_gripper, demo.points_gripper)
    assert back.name == demo.name and back.gripper == "robotiq_2f85"
    with pytest.raises(DemonstrationError, match="not found"):
        Demonstration.load(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(DemonstrationError, match="not a readable"):
        Demonstration.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", grasp_in_object=np.eye(4))
    with pytest.raises(DemonstrationError, match="missing"):
        Demonstration.load(tmp_path / "short.npz")


def test_every_bundled_category_has_demonstrations() -> None:
    for cat in ("mug", "cup", "bowl", "bottle", "box", "plate", "can", "open_box"):
        demos = load_bundled(cat)
        assert demos, cat
        if cat in ("cup", "bowl", "bottle", "can", "plate"):
            assert len(demos) >= 4  # rotated copies about the axis


@pytest.mark.slow
@pytest.mark.parametrize("category", ["mug", "bottle", "cup"])
def test_transfer_to_held_out_instances_lands_on_the_surface(category: str) -> None:
    model = load_model(category)
    demos = load_bundled(category)
    rng = np.random.default_rng(1)
    dists = []
    for k in range(2):
        mesh = procedural.generate(category, procedural.HELD_OUT_SEED_START + 20 + k)
        full = sample_surface(mesh, 3000, seed=k)
        fit = fit_shape(model, full, up=np.array([0.0, 0.0, 1.0]), mode="upright", seed=k)
        for demo in demos[:3]:
            g = transfer(demo, fit.completed, ROBOTIQ_2F85)
            if g is None:
                continue
            assert g.width_m <= ROBOTIQ_2F85.stroke_m
            # the held points, carried over, lie on the new object's real surface
            held = demo.points_gripper @ g.pose[:3, :3].T + g.pose[:3, 3]
            d = trimesh.proximity.closest_point(mesh, held)[1]
            dists.append(np.median(d))
            # and the fingers straddle the real object: surface points between the pads
            between = points_in_box(full, g.pose, ROBOTIQ_2F85.closing_region(g.width_m)).sum()
            assert between > 10
            # with open fingers clear of it
            assert colliding_points(g.pose, ROBOTIQ_2F85, g.width_m, full) <= 3
    del rng
    assert dists and np.median(dists) < 0.003


def _table_scene_object(category: str, shift=(0.0, 0.0)):
    mesh = procedural.generate(category, procedural.HELD_OUT_SEED_START + 3)
    mesh.apply_translation([shift[0], shift[1], -mesh.bounds[0, 2]])
    pts = sample_surface(mesh, 3000, seed=0)
    return mesh, pts


def test_grasp_through_the_table_or_a_neighbour_is_rejected() -> None:
    up, offset = np.array([0.0, 0.0, 1.0]), 0.0
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down
    pose[2, 3] = 0.01  # TCP 1 cm above the table: the fingertips go through it
    assert below_plane(pose, ROBOTIQ_2F85, 0.05, up, offset)
    pose[2, 3] = 0.08
    assert not below_plane(pose, ROBOTIQ_2F85, 0.05, up, offset)
    # a box standing right where the left finger goes
    _, neighbour = _table_scene_object("box", shift=(-0.045, 0.0))
    assert colliding_points(pose, ROBOTIQ_2F85, 0.05, neighbour) > 3


def test_stage_filters_collisions_and_ranks() -> None:
    model = load_model("cup")
    _, pts = _table_scene_object("cup")
    fit = fit_shape(model, pts, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "cup", fit)
    stage = GraspStage({"cup": load_bundled("cup")})
    free = stage.grasps(obj, np.zeros((0, 3)), np.array([0.0, 0.0, 1.0]), 0.0)
    assert free and all(free[i].score >= free[i + 1].score for i in range(len(free) - 1))
    # a wall of points right beside the cup on +x blocks the grasps that reach into it
    wall = np.stack(
        np.meshgrid(
            np.linspace(0.05, 0.07, 5), np.linspace(-0.1, 0.1, 40), np.linspace(0, 0.2, 40)
        ),
        -1,
    ).reshape(-1, 3)
    blocked = stage.grasps(obj, wall, np.array([0.0, 0.0, 1.0]), 0.0)
    assert len(blocked) < len(free)
    for g in blocked:
        assert colliding_points(g.pose, ROBOTIQ_2F85, g.width_m, wall) <= 3
    assert {"straddle", "fit", "clearance"} <= set(free[0].parts)


def test_a_users_demonstration_ranks_first_even_when_it_scores_lowest() -> None:
    # the README's promise; a score bonus alone lost it (a self-check error over 25 mm leaves
    # 0.05, and a lower clearance took that)
    model = load_model("cup")
    _, pts = _table_scene_object("cup")
    up = np.array([0.0, 0.0, 1.0])
    fit = fit_shape(model, pts, up=up, mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "cup", fit)
    bundled = load_bundled("cup")
    ranked = GraspStage({"cup": bundled}).grasps(obj, np.zeros((0, 3)), up, 0.0)
    worst = next(d for d in bundled if d.name == ranked[-1].source)
    assert ranked[0].score - ranked[-1].score > 0.1  # more than any bonus makes up
    mine = replace(
        worst, name="mine", metadata={**worst.metadata, "source": "user", "self_error_mm": 84.0}
    )
    got = GraspStage({"cup": [*bundled, mine]}).grasps(obj, np.zeros((0, 3)), up, 0.0)
    assert got[0].source == "mine"
    rest = got[1:]
    assert all(rest[i].score >= rest[i + 1].score for i in range(len(rest) - 1))


@pytest.mark.slow
def test_a_grasp_whose_way_in_is_blocked_is_dropped_though_its_final_pose_is_clear() -> None:
    """Points where the palm passes 10 cm before the grasp (a shelf, another object's top)
    and nowhere near the gripper at the grasp itself: only the approach-path check can see
    them, and it must drop that grasp."""
    model = load_model("cup")
    _, pts = _table_scene_object("cup")
    up = np.array([0.0, 0.0, 1.0])
    fit = fit_shape(model, pts, up=up, mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "cup", fit)
    stage = GraspStage({"cup": load_bundled("cup")})
    free = stage.grasps(obj, np.zeros((0, 3)), up, 0.0)
    best = free[0]
    palm = ROBOTIQ_2F85.boxes(best.width_m)["palm"]
    backed = palm.centre - [0.0, 0.0, stage.config.approach_m[-1]]  # in the grasp frame
    cluster = backed + np.random.default_rng(0).uniform(-0.005, 0.005, (60, 3))
    obstacle = cluster @ best.pose[:3, :3].T + best.pose[:3, 3]
    assert colliding_points(best.pose, ROBOTIQ_2F85, best.width_m, obstacle) == 0
    kept = stage.grasps(obj, obstacle, up, 0.0)
    assert kept, "grasps from other directions remain"
    assert not any(np.allclose(g.pose, best.pose, atol=1e-9) for g in kept)


def test_fallback_gives_antipodal_grasps_on_a_box_cloud() -> None:
    box = trimesh.creation.box(extents=[0.12, 0.05, 0.08])
    box.apply_translation([0.0, 0.0, 0.04])
    pts = sample_surface(box, 2000, seed=0)
    grasps = geometric_grasps(pts, np.array([0.0, 0.0, 1.0]), ROBOTIQ_2F85)
    assert grasps and all(g.source.startswith("geometric") for g in grasps)
    top = grasps[0]
    closing = top.pose[:3, 0]
    assert abs(closing[1]) > 0.99  # across the 5 cm side
    assert 0.05 <= top.width_m <= 0.07
    assert top.pose[:3, 2] @ np.array([0.0, 0.0, 1.0]) < -0.99  # from above
    # antipodal: the pads face surface points on both sides
    local = (pts - top.pose[:3, 3]) @ top.pose[:3, :3]
    near = (np.abs(local[:, 1]) < 0.01) & (np.abs(local[:, 2]) < 0.015)
    assert local[near, 0].min() < -0.02 and local[near, 0].max() > 0.02
    assert len(held_points(pts, top.pose, ROBOTIQ_2F85)) > 20


@pytest.mark.slow
def test_when_every_transferred_grasp_is_blocked_the_fallback_still_grasps() -> None:
    model = load_model("cup")
    _, pts = _table_scene_object("cup")
    fit = fit_shape(model, pts, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "cup", fit)
    # a demonstration whose transfer always approaches from below the table: never feasible
    demo = load_bundled("cup")[0]
    flip = np.diag([1.0, -1.0, -1.0])  # the same held points, the gripper turned over
    flipped = Demonstration(
        **{**demo.__dict__, "name": "cup.from_below", "points_gripper": demo.points_gripper @ flip}
    )
    stage = GraspStage({"cup": [flipped]})
    assert all(c.source == "cup.from_below" for c in stage.candidates(obj, np.array([0, 0, 1.0])))
    got = stage.grasps(obj, np.zeros((0, 3)), np.array([0.0, 0.0, 1.0]), 0.0)
    assert got and all(g.source.startswith("geometric") for g in got)


def test_a_finger_that_would_land_on_the_seen_object_opens_and_recentres() -> None:
    """A grasp 4 mm too narrow and 3 mm off-centre for a 70 mm box (the fit's error): the
    stage opens and re-centres it so both fingers clear what was seen; a box wider than the
    stroke gets no grasp; a grasp already clear is left as it is."""
    from warpgrasp.pipelines.grasp import Candidate

    box = trimesh.creation.box(extents=[0.07, 0.12, 0.10])
    box.apply_translation([0.0, 0.0, 0.05])
    seen = sample_surface(box, 6000, seed=0)
    down = grasp_frame(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), [0.003, 0, 0.085])
    stage = GraspStage({})
    tight = stage._clear_fingers(Candidate(down, 0.066, "box.top"), seen)
    assert tight is not None and tight.parts["opened_mm"] > 4
    local = (seen - tight.pose[:3, 3]) @ tight.pose[:3, :3]
    for name, b in ROBOTIQ_2F85.boxes(tight.width_m).items():
        assert not np.all(np.abs(local - b.centre) <= b.half, axis=1).any(), name
    assert abs(tight.pose[0, 3]) < 0.001  # centred on the box again
    clear = Candidate(down, 0.08, "box.top")
    assert stage._clear_fingers(clear, seen) is clear
    wide = trimesh.creation.box(extents=[0.084, 0.12, 0.10])
    wide.apply_translation([0.0, 0.0, 0.05])
    narrow = Candidate(grasp_frame([0, 0, -1.0], [1.0, 0, 0], [0, 0, 0.085]), 0.07, "box.top")
    assert stage._clear_fingers(narrow, sample_surface(wide, 6000, seed=0)) is None


def test_a_grasp_whose_palm_meets_the_object_backs_off_along_its_approach() -> None:
    """A rim grasp transferred from a shallower model sits too deep: the palm is 7.5 mm into
    the top. It backs off by that plus clearance; one needing more than half the pad depth
    is dropped."""
    from warpgrasp.pipelines.grasp import Candidate

    box = trimesh.creation.box(extents=[0.05, 0.05, 0.10])
    box.apply_translation([0.0, 0.0, 0.05])
    pts = sample_surface(box, 6000, seed=0)
    palm_behind = ROBOTIQ_2F85.finger_length_m - ROBOTIQ_2F85.pad_depth_m / 2  # 37.5 mm
    stage = GraspStage({})
    tcp_z = 0.10 - palm_behind - 0.0075
    deep = Candidate(grasp_frame([0, 0, -1.0], [1.0, 0, 0], [0, 0, tcp_z]), 0.06, "cup.rim")
    out = stage._back_off_palm(deep, pts, 0.004)
    assert out is not None and out.parts["backed_off_mm"] == pytest.approx(11.5, abs=0.6)
    assert out.pose[2, 3] == pytest.approx(tcp_z + 0.0115, abs=0.0006)
    palm = ROBOTIQ_2F85.boxes(0.06)["palm"]
    assert points_in_box(pts, out.pose, palm).sum() == 0
    deeper = Candidate(grasp_frame([0, 0, -1.0], [1.0, 0, 0], [0, 0, tcp_z - 0.015]), 0.06, "x")
    assert stage._back_off_palm(deeper, pts, 0.004) is None
    clear = Candidate(grasp_frame([0, 0, -1.0], [1.0, 0, 0], [0, 0, 0.085]), 0.06, "x")
    assert stage._back_off_palm(clear, pts, 0.004) is clear


@pytest.mark.slow
def test_an_object_fitted_as_the_wrong_category_still_gets_a_grasp_from_what_was_seen() -> None:
    """A cup fitted with the bowl model: the bowl's rim grasps and its wide completed shape
    give nothing feasible, so the grasps come from the observed cloud."""
    _, pts = _table_scene_object("cup")
    fit = fit_shape(load_model("bowl"), pts, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "bowl", fit)
    wide = fit.completed.copy()
    wide[:, :2] *= 3.0  # a completed shape no stroke takes, as a wrong model can give
    obj.fit = replace(fit, completed=wide)
    got = GraspStage({}).grasps(obj, np.zeros((0, 3)), np.array([0.0, 0.0, 1.0]), 0.0)
    assert got and all(g.source.startswith("geometric") for g in got)
    assert all(g.width_m <= ROBOTIQ_2F85.stroke_m for g in got)


def test_a_grasp_into_the_table_backs_off_until_the_fingertips_clear_it() -> None:
    up = np.array([0.0, 0.0, 1.0])
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # straight down onto the rim
    pose[:3, 3] = [0.1, 0.0, 0.012]  # pads centred 12 mm up: the tips would dig in 5.5 mm
    from warpgrasp.pipelines.grasp import Candidate

    stage = GraspStage({})
    assert below_plane(pose, ROBOTIQ_2F85, 0.03, up, 0.0)
    lifted = stage._lifted_off_table(Candidate(pose, 0.03, "plate.rim"), up, 0.0)
    assert lifted is not None and not below_plane(lifted.pose, ROBOTIQ_2F85, 0.03, up, 0.0)
    assert 5 < lifted.parts["lifted_mm"] < 12 and lifted.pose[2, 3] > pose[2, 3]
    deep = pose.copy()
    deep[2, 3] = -0.02  # would need more than half the pad to back off: rejected
    assert stage._lifted_off_table(Candidate(deep, 0.03, "plate.rim"), up, 0.0) is None


@pytest.mark.slow
def test_a_gripper_from_a_yaml_or_json_file_drives_the_pipeline(tmp_path: Path) -> None:
    import json

    import yaml

    from warpgrasp.models.grasping.gripper import load_gripper
    from warpgrasp.pipelines.factory import build_pipeline
    from warpgrasp.settings import Settings, SettingsError

    small = {**ROBOTIQ_2F85.to_json(), "name": "narrow_jaw", "stroke_m": 0.06}
    (tmp_path / "narrow.yaml").write_text(yaml.safe_dump(small))
    (tmp_path / "narrow.json").write_text(json.dumps(small))
    for name in ("narrow.yaml", "narrow.json"):
        g = load_gripper(tmp_path / name)
        assert g.name == "narrow_jaw" and g.stroke_m == 0.06
    assert load_gripper("franka_hand") is FRANKA_HAND
    (tmp_path / "bad.yaml").write_text("stroke_m: [unclosed")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_gripper(tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump({**small, "strok_m": 0.05}))
    with pytest.raises(ValueError, match="unknown keys"):
        load_gripper(tmp_path / "typo.yaml")
    with pytest.raises(SettingsError, match="gripper"):
        Settings.from_env({"WARPGRASP_GRIPPER": "no_such_gripper"})
    settings = Settings.from_env({"WARPGRASP_GRIPPER": str(tmp_path / "narrow.yaml")})
    pipeline = build_pipeline(settings, {"cup": load_model("cup")})
    assert pipeline.grasps.gripper.stroke_m == 0.06
    _, pts = _table_scene_object("cup")
    fit = fit_shape(load_model("cup"), pts, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    obj = ShapedObject(ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1)), "cup", fit)
    got = pipeline.grasps.grasps(obj, np.zeros((0, 3)), np.array([0.0, 0.0, 1.0]), 0.0)
    assert got and all(g.width_m <= 0.06 for g in got)  # the cup's side is too wide: rims only


def test_batched_collision_counts_match_one_box_at_a_time() -> None:
    from warpgrasp.models.grasping.collision import colliding_counts

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.15, 0.15, size=(4000, 3))
    poses = np.tile(np.eye(4), (12, 1, 1))
    poses[:, :3, :3] = random_rotations(12, rng)
    poses[:, :3, 3] = rng.uniform(-0.05, 0.05, size=(12, 3))
    widths = rng.uniform(0.0, 0.085, size=12)
    got = colliding_counts(poses, widths, ROBOTIQ_2F85, points)
    want = [
        sum(points_in_box(points, p, b).sum() for b in ROBOTIQ_2F85.boxes(w).values())
        for p, w in zip(poses, widths, strict=True)
    ]
    assert got.tolist() == want and max(want) > 50  # the boxes really are full of points
    far = poses.copy()
    far[:, :3, 3] += 10.0
    assert colliding_counts(far, widths, ROBOTIQ_2F85, points).sum() == 0
