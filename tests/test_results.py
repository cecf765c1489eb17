"""The result's helpers: meshes as trimesh, grasps as arrays, and the world frame."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warpgrasp.frames import FrameError
from warpgrasp.models.shape.rotations import random_rotations
from warpgrasp.results import FitInfo, Grasp, MaskRLE, Mesh, ObjectResult, Pose, PredictResult


def rigid(rng: np.random.Generator) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = random_rotations(1, rng)[0]
    t[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return t


@pytest.fixture
def result() -> PredictResult:
    rng = np.random.default_rng(4)
    box = trimesh.creation.box(extents=[0.1, 0.06, 0.04])
    box.apply_transform(rigid(rng))
    grasps = [
        Grasp(pose=Pose.from_matrix(rigid(rng)), width_m=0.05, score=s, source="demo")
        for s in (0.9, 0.5)
    ]
    obj = ObjectResult(
        id=3,
        label="box",
        score=0.8,
        num_points=1000,
        pose=Pose.from_matrix(rigid(rng)),
        scale=[1.0, 1.0, 1.0],
        latent=[],
        fit=FitInfo(loss=0.0, model="box", mode="upright", observed_chamfer_mm=2.0, seconds=0.1),
        mesh=Mesh(vertices=box.vertices.tolist(), faces=box.faces.tolist()),
        grasps=grasps,
    )
    return PredictResult(frame_id="f", objects=[obj])


def test_to_world_moves_every_pose_and_leaves_the_original_alone(result) -> None:
    cam_to_world = rigid(np.random.default_rng(9))
    world = result.to_world(cam_to_world)
    obj, before = world.objects[0], result.objects[0]
    assert before.pose_world is None and all(g.pose_world is None for g in before.grasps)
    assert obj.pose_world is not None
    np.testing.assert_allclose(obj.pose_world.as_array(), cam_to_world @ obj.pose.as_array())
    np.testing.assert_allclose(
        obj.grasp_matrices(world=True), cam_to_world @ before.grasp_matrices(), atol=1e-12
    )
    # the world-frame mesh is the camera-frame mesh moved, point for point
    moved = obj.mesh_trimesh(cam_to_world).vertices
    cam = before.mesh_trimesh().vertices
    np.testing.assert_allclose(moved, cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3])
    # and it survives the wire
    again = PredictResult.model_validate_json(world.model_dump_json())
    np.testing.assert_allclose(
        again.objects[0].grasp_matrices(world=True), obj.grasp_matrices(True)
    )


def test_grasps_come_best_first_as_four_by_four_arrays(result) -> None:
    obj = result.objects[0]
    obj.grasps = obj.grasps[::-1]  # worst first, as a user might build or edit a result
    m = obj.grasp_matrices()
    assert m.shape == (2, 4, 4)
    np.testing.assert_allclose(m[0], obj.grasps[1].pose.as_array())  # the 0.9 one
    np.testing.assert_allclose(m[1], obj.grasps[0].pose.as_array())
    np.testing.assert_allclose(m[:, 3], [[0, 0, 0, 1]] * 2)
    obj.set_world(np.eye(4))
    np.testing.assert_allclose(obj.grasp_matrices(world=True), m)


def test_world_helpers_refuse_what_they_cannot_do(result) -> None:
    with pytest.raises(ValueError, match=r"object 3 has no world poses.*to_world"):
        result.objects[0].grasp_matrices(world=True)
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    for bad in (sheared, np.eye(3), np.full((4, 4), np.nan)):
        with pytest.raises(FrameError, match="camera_to_world"):
            result.to_world(bad)
    with pytest.raises(FrameError, match="camera_to_world"):
        result.objects[0].mesh_trimesh(sheared)
    no_mesh = result.objects[0].model_copy(update={"mesh": None})
    with pytest.raises(ValueError, match="include_mesh"):
        no_mesh.mesh_trimesh()


def test_rle_round_trip() -> None:
    m = np.zeros((5, 7), dtype=bool)
    m[1:3, 2:6] = True
    m[0, 0] = True
    assert np.array_equal(MaskRLE.encode(m).decode(), m)
    rle = MaskRLE.encode(m)
    assert (
        rle.counts[0] == 0 and sum(rle.counts) == 35
    )  # starts with a (zero-length) background run
