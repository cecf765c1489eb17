"""One pose parser for every input that takes a pose: a 4x4 matrix or a result's Pose object."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from warpgrasp.frames import FrameError, parse_pose
from warpgrasp.results import Pose, PredictResult


def a_pose(seed: int = 0) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    m[:3, 3] = [0.1, -0.2, 0.7]
    return m


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_a_result_pose_object_round_trips_in_every_form(seed: int) -> None:
    m = a_pose(seed)
    pose = Pose.from_matrix(m).model_dump()  # as /predict writes it
    for form in (
        m.tolist(),
        m,
        pose,
        {"matrix": pose["matrix"]},
        {"position": pose["position"], "quaternion_xyzw": pose["quaternion_xyzw"]},
        Pose.from_matrix(m),
    ):
        assert np.abs(parse_pose(form, "gripper_pose") - m).max() < 1e-9


def test_position_and_quaternion_follow_scipys_xyzw_order() -> None:
    q = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_quat()  # [x, y, z, w]
    m = parse_pose({"position": [1.0, 2.0, 3.0], "quaternion_xyzw": q.tolist()}, "p")
    assert np.allclose(m[:3, :3], Rotation.from_quat(q).as_matrix())
    assert np.allclose(m[:3, 3], [1, 2, 3]) and np.allclose(m[3], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("value", "field", "says"),
    [
        ({}, "gripper_pose", "needs matrix, or position and quaternion_xyzw"),
        ({"matrix": [[1, 0], [0, 1]]}, "gripper_pose.matrix", "4x4"),
        ({"matrix": [[1, 0, 0], [0, 1]]}, "gripper_pose.matrix", "numbers"),  # ragged
        ({"position": [0, 0, 0]}, "gripper_pose", "quaternion_xyzw"),
        ({"position": [0, 0], "quaternion_xyzw": [0, 0, 0, 1]}, "gripper_pose.position", "3"),
        (
            {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 2]},
            "gripper_pose.quaternion_xyzw",
            "unit",
        ),
        ({"pose": np.eye(4).tolist()}, "gripper_pose", "unknown keys"),
        ("[[1,0,0,0]]", "gripper_pose", "not text"),
        (np.diag([1.0, 1.0, -1.0, 1.0]).tolist(), "gripper_pose", "rigid"),  # a reflection
        ([[np.nan] * 4] * 4, "gripper_pose", "finite"),
        (None, "gripper_pose", "4x4"),
    ],
)
def test_anything_else_is_refused_with_the_field_named(value, field: str, says: str) -> None:
    with pytest.raises(FrameError, match=says) as err:
        parse_pose(value, "gripper_pose")
    assert err.value.field == field


def test_matrix_and_parts_that_disagree_are_refused() -> None:
    pose = Pose.from_matrix(a_pose(1)).model_dump()
    pose["position"] = [9.0, 9.0, 9.0]
    with pytest.raises(FrameError, match="different poses"):
        parse_pose(pose, "gripper_pose")


def test_to_world_takes_a_pose_object() -> None:
    result = PredictResult(frame_id="f", timings_ms={}, objects=[])
    ext = a_pose(2)
    assert result.to_world(Pose.from_matrix(ext)).objects == []
    with pytest.raises(FrameError, match="camera_to_world"):
        result.to_world({"matrix": [[1.0]]})
