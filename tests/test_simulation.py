"""The pybullet grasp trial: a good grasp holds, a grasp in the air or through the object does
not, and trials repeat exactly; the evaluation script runs end to end on one scene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="needs the sim extra: pip install 'warpgrasp[sim]'")

from warpgrasp.models.grasping.gripper import ROBOTIQ_2F85, grasp_frame
from warpgrasp.simulation import GraspSimulator
from warpgrasp.synthetic import place_objects

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene():
    objects = place_objects(["box", "bottle"], np.random.default_rng(4))
    return objects, GraspSimulator([o.mesh for o in objects])


def across_narrow_side(obj, height_below_top: float = 0.025):
    """A top-down grasp across the object's narrower horizontal side, from its true pose."""
    rot = obj.pose[:3, :3]
    local = (obj.mesh.vertices - obj.pose[:3, 3]) @ rot
    ext = local.max(0) - local.min(0)
    centre = rot @ ((local.max(0) + local.min(0)) / 2) + obj.pose[:3, 3]
    axis = int(np.argmin(ext[:2]))
    tcp = np.array([centre[0], centre[1], obj.mesh.bounds[1, 2] - height_below_top])
    return grasp_frame(np.array([0.0, 0.0, -1.0]), rot[:, axis], tcp), float(ext[axis])


@pytest.mark.slow
def test_a_good_grasp_lifts_and_holds(scene) -> None:
    objects, sim = scene
    for k, obj in enumerate(objects):
        pose, width = across_narrow_side(obj)
        assert width + 0.01 < ROBOTIQ_2F85.stroke_m
        out = sim.trial(k, pose, width + 0.01)
        assert out.success and out.reason == "held", (obj.category, out)
        assert 0.09 < out.lifted_m < 0.11  # lifted the full 10 cm


def test_a_grasp_in_the_air_or_through_the_object_fails(scene) -> None:
    objects, sim = scene
    pose, width = across_narrow_side(objects[0])
    air = pose.copy()
    air[:3, 3] += [0.3, 0.3, 0.0]  # nowhere near anything
    out = sim.trial(0, air, width)
    assert not out.success and out.reason == "dropped" and abs(out.lifted_m) < 0.005
    inside = pose.copy()
    inside[:3, 3] = objects[0].mesh.bounds.mean(0)  # the pre-grasp pose inside the object
    inside[:3, 3] -= inside[:3, 2] * -0.1  # (trial starts 10 cm back along the approach)
    out = sim.trial(0, inside, width)
    assert not out.success and out.reason == "collided at start"


def test_too_narrow_an_opening_does_not_hold(scene) -> None:
    objects, sim = scene
    pose, width = across_narrow_side(objects[0])
    out = sim.trial(0, pose, width - 0.03)  # the fingers land on the top instead
    assert not out.success


def test_trials_repeat_exactly(scene) -> None:
    objects, sim = scene
    pose, width = across_narrow_side(objects[1])
    a, b = sim.trial(1, pose, width + 0.01), sim.trial(1, pose, width + 0.01)
    assert a == b


@pytest.mark.slow
def test_a_plate_held_by_its_rim_stays_in_the_gripper() -> None:
    """Held off-centre, a plate hangs from the pads: the trial must still see it held (its
    centre rises less than the hand), and friction must not let it creep round the pads."""
    (plate,) = place_objects(["plate"], np.random.default_rng(1))
    sim = GraspSimulator([plate.mesh])
    centre = plate.mesh.bounds.mean(0)
    r = plate.mesh.extents[0] / 2
    rim = np.array([centre[0] - r + 0.008, centre[1], plate.mesh.bounds[1, 2] - 0.006])
    pose = grasp_frame(np.array([0.5, 0.0, -0.866]), np.array([1.0, 0.0, 0.0]), rim)
    out = sim.trial(0, pose, 0.03)
    assert out.success and out.reason == "held", out
    # its lowest point left the table by most of the lift: it is held level, not swinging
    assert out.lifted_m > 0.07


def test_the_fingers_stay_centred_on_what_they_hold(scene) -> None:
    """The 2F-85's fingers are coupled: a side grasp of a tall bottle does not slide it sideways
    while held (two free finger joints let it drift several centimetres in the hold)."""
    objects, sim = scene
    bottle = objects[1]
    centre = bottle.mesh.bounds.mean(0)
    r = bottle.mesh.extents[0] / 2
    tcp = np.array([centre[0], centre[1] - r + 0.012, 0.4 * bottle.mesh.bounds[1, 2]])
    pose = grasp_frame(np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), tcp)
    out = sim.trial(1, pose, 2 * r + 0.01)
    assert out.success and out.reason == "held", out


@pytest.mark.slow
def test_grasp_success_benchmark_runs_on_one_scene(tmp_path) -> None:
    out = tmp_path / "trials.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / "grasp_success.py"), "--scenes", "1",
         "--no-report", "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert len(data["trials"]) == 3  # three objects a scene
    for t in data["trials"]:
        assert set(t) >= {"category", "found", "warped", "fallback", "naive"}
    assert "warped top-1" in proc.stdout  # the table was printed


def _inside_any(points: np.ndarray, parts: list[np.ndarray]) -> np.ndarray:
    """Which points (P, 3) lie inside at least one convex part (its vertices (V, 3))."""
    from scipy.spatial import ConvexHull

    inside = np.zeros(len(points), bool)
    for vertices in parts:
        eq = ConvexHull(vertices).equations  # n.x + c <= 0 inside
        inside |= (points @ eq[:, :3].T + eq[:, 3]).max(axis=1) <= 0.0
    return inside


@pytest.mark.slow
def test_component_parts_keep_the_space_between_a_branch_and_its_post_free(
    tmp_path, monkeypatch
) -> None:
    """A post with a straight branch rising from it, and a ring (not convex) beside them:
    the post and the branch are each their own hull, exactly; the ring is decomposed alone.
    Points in the crook between the branch and the post, in the ring's hole, and 2 mm off the
    branch's surface are inside no part. On a procedural mug tree, V-HACD of the whole at its
    default resolution stands about a voxel proud of the surface: 32% of the points 2 mm out
    from it lie inside its parts, 4% inside these (where the post meets the base; measured)."""
    import trimesh

    import warpgrasp.simulation as sim
    from warpgrasp.models.shape import procedural

    monkeypatch.setattr(sim, "CACHE", tmp_path)
    rise = np.radians(30.0)
    d = np.array([np.cos(rise), 0.0, np.sin(rise)])
    root = np.array([0.0, 0.0, 0.2])
    post = trimesh.creation.cylinder(0.012, 0.3, sections=16)
    post.apply_translation([0.0, 0.0, 0.15])
    branch = trimesh.creation.cylinder(0.005, segment=[root, root + 0.1 * d], sections=12)
    ring = trimesh.creation.annulus(r_min=0.02, r_max=0.03, height=0.01)
    ring.apply_translation([0.0, 0.15, 0.05])
    mesh = trimesh.util.concatenate([post, branch, ring])
    parts = sim.read_parts(sim.component_parts(mesh))
    volumes = [trimesh.convex.convex_hull(p).volume for p in parts]
    for convex in (post, branch):  # each its own hull, exactly
        assert np.isclose(volumes, convex.volume, rtol=1e-6).sum() == 1
    assert len(parts) >= 2 + 3  # the ring is several parts
    crook = root + 0.06 * d - np.array([0.0, 0.0, 0.02])  # under the branch, off the post
    hole = np.array([0.0, 0.15, 0.05])
    assert not _inside_any(np.stack([crook, hole]), parts).any()
    # the solid stays covered: points inside each component are inside some part
    in_ring = [0.025 * np.cos(0.3), 0.15 + 0.025 * np.sin(0.3), 0.05]  # off V-HACD's cuts
    inner = np.vstack([root + 0.05 * d, [0.0, 0.0, 0.1], in_ring])
    assert _inside_any(inner, parts).all()
    off_branch = root + 0.05 * d + [0.0, 0.005 + 0.002, 0.0]
    assert not _inside_any(off_branch[None], parts).any()
    tree = procedural.generate("mug_tree", procedural.HELD_OUT_SEED_START)
    on, face = trimesh.sample.sample_surface(tree, 3000, seed=0)
    proud = np.asarray(on) + tree.face_normals[face] * 0.002  # 2 mm off the surface
    assert _inside_any(proud, sim.read_parts(sim.convex_parts(tree))).mean() > 0.15
    assert _inside_any(proud, sim.read_parts(sim.component_parts(tree))).mean() < 0.1
    again = sim.component_parts(mesh)  # cached
    assert again.read_text() == sim.component_parts(mesh).read_text()
