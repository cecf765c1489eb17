"""Placement through a real server, the SDK and the CLI: a bowl and a mug on a rendered
table; the bowl's predicted place is on the mug's rim, the gripper's place pose is the pick
grasp carried by the child's motion, and a request the frame cannot serve is a 422 that names
its field."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.clients import Client, WarpgraspError
from warpgrasp.synthetic import tabletop_scene

from .live_server import live_server

pytestmark = pytest.mark.e2e

EXE = shutil.which("warpgrasp") or str(Path(sys.executable).with_name("warpgrasp"))


@pytest.fixture(scope="module")
def bowl_and_mug():
    return tabletop_scene(["bowl", "mug"], seed=2)


def _check_on_the_rim(scene, result) -> None:
    mug = next(o for o in scene.objects if o.category == "mug")
    bowl = result.child.mesh_trimesh()
    bowl.apply_transform(scene.camera_pose @ result.motion.as_array())  # where it goes, world
    # measured on seeds 0-3: 7-20 mm off the mug's axis, its bottom 1-4 mm inside the rim
    assert np.linalg.norm(bowl.bounds.mean(0)[:2] - mug.mesh.bounds.mean(0)[:2]) < 0.04
    assert -0.012 < bowl.bounds[0, 2] - mug.mesh.bounds[1, 2] < 0.01


def test_place_a_bowl_on_a_mug_through_the_server(bowl_and_mug):
    scene = bowl_and_mug
    with live_server() as url, Client(url, timeout=120) as client:
        result = client.place(scene.frame, child="bowl", parent="mug")
        assert (result.child.label, result.parent.label, result.demonstration) == (
            "bowl",
            "mug",
            "bowl_on_mug",
        )
        _check_on_the_rim(scene, result)
        assert (
            result.grasp is not None
            and result.place_pose is not None
            and result.pre_place_pose is not None
        )
        want = result.motion.as_array() @ result.grasp.pose.as_array()
        assert np.allclose(result.place_pose.as_array(), want, atol=1e-9)
        # the pre-place pose is 6 cm above the place pose (the demonstration's approach)
        lift = scene.camera_pose[:3, :3] @ (
            result.pre_place_pose.position - np.asarray(result.place_pose.position)
        )
        assert np.allclose(lift, [0, 0, 0.06], atol=0.005)
        assert 0 < result.score <= 1 and result.penetration_m < 0.003
        for request, field in [
            ({"child": "bowl", "parent": "mug_tree"}, "parent"),  # no tree in the frame
            ({"child": "giraffe", "parent": "mug"}, "child"),
            ({"child": "bowl", "parent": "mug", "child_id": 9}, "child_id"),
            ({"child": "bowl", "parent": "mug", "demonstration": "nope"}, "demonstration"),
            ({"child": "bowl", "parent": "open_box"}, "parent"),  # no demonstration for it
        ]:
            with pytest.raises(WarpgraspError) as err:
                client.place(scene.frame, **request)
            assert err.value.status == 422, (request, err.value)
            assert err.value.field == field, (request, err.value)


def test_place_from_the_command_line(tmp_path, bowl_and_mug):
    scene = bowl_and_mug
    frame_dir = scene.frame.save(tmp_path / "frame")
    out = tmp_path / "place.json"
    run = subprocess.run(
        [EXE, "place", str(frame_dir), "--child", "bowl", "--parent", "mug", "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert (
        "bowl 0 on mug 1 by bowl_on_mug" in run.stdout
        or "bowl 1 on mug 0 by bowl_on_mug" in run.stdout
    )
    from warpgrasp.results import PlaceResult

    _check_on_the_rim(scene, PlaceResult.model_validate(json.loads(out.read_text())))
    bad = subprocess.run(
        [EXE, "place", str(frame_dir), "--child", "mug", "--parent", "mug_tree"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and "--parent: no mug_tree in the frame" in bad.stderr, bad.stderr
