"""Placement through a real server, the SDK and the CLI: a bowl and a mug on a rendered
table; the bowl's predicted place is on the mug's rim, the gripper's place pose is the pick
grasp carried by the child's motion, and a request the frame cannot serve is a 422 that names
its field."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from warpgrasp.clients import Client, WarpgraspError
from warpgrasp.frames import encode_png
from warpgrasp.models.placing.predict import RELEASE_CLEARANCE_M
from warpgrasp.pipelines.place_demonstrations import SELF_ERROR_WARN_MM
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
    # where it rests (let go RELEASE_CLEARANCE_M above that: 10.1 mm above the rim on seed 2)
    assert np.linalg.norm(bowl.bounds.mean(0)[:2] - mug.mesh.bounds.mean(0)[:2]) < 0.04
    gap = bowl.bounds[0, 2] - mug.mesh.bounds[1, 2] - RELEASE_CLEARANCE_M
    assert -0.012 < gap < 0.01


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
        # the same placement as the service's page
        form = {
            "color": ("color.png", encode_png(scene.frame.color), "image/png"),
            "depth": ("depth.png", encode_png(scene.frame.depth), "image/png"),
        }
        data = {
            "camera": json.dumps(scene.frame.camera.to_json()),
            "request": json.dumps({"child": "bowl", "parent": "mug"}),
        }
        page = httpx.post(f"{url}/viewer/place", files=form, data=data, timeout=120)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "bowl at the placement" in page.text and "gripper at the placement" in page.text
        assert re.findall(r'<script src="([^"]*)"', page.text) == ["/viewer/plotly.min.js"]
        data["request"] = json.dumps({"child": "bowl", "parent": "mug_tree"})
        bad = httpx.post(f"{url}/viewer/place", files=form, data=data, timeout=120)
        assert bad.status_code == 422 and bad.json()["field"] == "parent", bad.text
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
    page = tmp_path / "place.html"
    run = subprocess.run(
        [EXE, "place", str(frame_dir), "--child", "bowl", "--parent", "mug", "--json", str(out),
         "--html", str(page)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    html = page.read_text()
    traces = json.loads(html.split("const traces = ", 1)[1].split(";\n", 1)[0])
    names = [t["name"] for t in traces]
    assert "observed cloud" in names and any(n.endswith("bowl at the placement") for n in names)
    assert "gripper at the placement" in names and "gripper before it (pre-place)" in names
    assert "placement in frame" in html and "by bowl_on_mug" in html and "Plotly" in html
    assert (
        "bowl 0 on mug 1 by bowl_on_mug" in run.stdout
        or "bowl 1 on mug 0 by bowl_on_mug" in run.stdout
    )
    from warpgrasp.results import PlaceResult

    result = PlaceResult.model_validate(json.loads(out.read_text()))
    _check_on_the_rim(scene, result)
    placed = next(t for t in traces if t["name"].endswith("bowl at the placement"))
    moved = result.child.mesh_trimesh()
    moved.apply_transform(result.motion.as_array())  # the page draws the bowl where it goes
    drawn = np.column_stack([placed["x"], placed["y"], placed["z"]])
    assert np.abs(drawn.mean(0) - moved.vertices.mean(0)).max() < 1e-3
    bad = subprocess.run(
        [EXE, "place", str(frame_dir), "--child", "mug", "--parent", "mug_tree"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and "--parent: no mug_tree in the frame" in bad.stderr, bad.stderr


def _rim(mesh) -> tuple[np.ndarray, float]:
    """The centre (x, y) of a mug's rim and its height, world frame."""
    v = mesh.vertices
    top = float(v[:, 2].max())
    return v[v[:, 2] > top - 0.003, :2].mean(0), top


def _bowl_onto_mug(scene) -> np.ndarray:
    """The demonstrated motion (world frame): the scene's bowl lifted and set centred on the
    mug's rim, 2 mm above it."""
    bowl = next(o for o in scene.objects if o.category == "bowl").mesh
    mug = next(o for o in scene.objects if o.category == "mug").mesh
    centre, top = _rim(mug)
    motion = np.eye(4)
    motion[:3, 3] = [*(centre - bowl.bounds.mean(0)[:2]), top - bowl.bounds[0, 2] + 0.002]
    return motion


def _check_centred_on_the_rim(scene, result) -> None:
    mug = next(o for o in scene.objects if o.category == "mug").mesh
    centre, top = _rim(mug)
    bowl = result.child.mesh_trimesh()
    bowl.apply_transform(scene.camera_pose @ result.motion.as_array())
    # measured on seeds 0, 1, 3, 4, 5: 3.6-13.7 mm off the rim's centre, its bottom -0.9 to
    # 2.5 mm from the rim's top where the transfer put it. A bowl put on the mug's axis is let
    # go higher, by the lift the result reports (refined_m: RELEASE_CLEARANCE_M and what
    # cleared the fits): with the fits held to the table (2026-12-25) seeds 3 and 4 are, 5.7
    # and 5.5 mm off the centre, their bottoms -0.9 and -2.4 mm from the rim before that lift
    assert np.linalg.norm(bowl.bounds.mean(0)[:2] - centre) < 0.03
    assert -0.005 < bowl.bounds[0, 2] - top - result.refined_m < 0.006


def test_a_placement_demonstrated_on_one_frame_transfers_to_other_instances(tmp_path):
    """Recorded through the server from a rendered bowl and mug with the bowl's motion onto
    the mug (world frame), listed, used by name on new instances, refused twice, removed."""
    demo_scene = tabletop_scene(["bowl", "mug"], seed=2)
    with live_server() as url, Client(url, timeout=120) as client:
        recorded = client.add_place_demonstration(
            demo_scene.frame, child="bowl", parent="mug", name="mine",
            motion=_bowl_onto_mug(demo_scene), frame_of_pose="world",
        )  # fmt: skip
        assert (recorded["child"], recorded["parent"], recorded["source"]) == (
            "bowl",
            "mug",
            "user",
        )
        # the best of three fresh searches: 1.6-6.1 mm over five draws of the clouds; 5.3 mm
        # on 2026-12-21 (whole clouds, mug fits swept in yaw). Over the warning threshold it
        # warns (the self-check's known defect: see the strict xfail below)
        assert recorded["self_error_mm"] < 8.0
        assert ("warning" in recorded) == (recorded["self_error_mm"] > SELF_ERROR_WARN_MM)
        assert len(recorded["self_errors_mm"]) == 3
        assert recorded["on_rod"] is False  # a bowl sits on a mug's rim, not on its handle
        names = {d["name"]: d["source"] for d in client.place_demonstrations()}
        assert names["mine"] == "user" and names["bowl_on_mug"] == "bundled"
        scene = tabletop_scene(["bowl", "mug"], seed=3)
        result = client.place(scene.frame, child="bowl", parent="mug", demonstration="mine")
        assert result.demonstration == "mine"
        _check_centred_on_the_rim(scene, result)
        with pytest.raises(WarpgraspError) as err:
            client.add_place_demonstration(
                demo_scene.frame, child="bowl", parent="mug", name="mine"
            )
        assert err.value.status == 409
        with pytest.raises(WarpgraspError) as err:  # a frame without the parent
            client.add_place_demonstration(
                tabletop_scene(["bowl"], seed=2).frame, child="bowl", parent="mug", name="none"
            )
        assert err.value.status == 422 and err.value.field == "parent", err.value
        client.delete_place_demonstration("mine")
        assert "mine" not in {d["name"] for d in client.place_demonstrations()}
        with pytest.raises(WarpgraspError) as err:
            client.place(scene.frame, child="bowl", parent="mug", demonstration="mine")
        assert err.value.status == 422 and err.value.field == "demonstration"


def test_a_placement_demonstration_from_the_command_line(tmp_path):
    demo_scene = tabletop_scene(["bowl", "mug"], seed=2)
    scene = tabletop_scene(["bowl", "mug"], seed=4)
    demo_dir, frame_dir = demo_scene.frame.save(tmp_path / "demo"), scene.frame.save(tmp_path / "f")
    (tmp_path / "motion.json").write_text(json.dumps(_bowl_onto_mug(demo_scene).tolist()))
    env = {**os.environ, "WARPGRASP_DEMONSTRATIONS_DIR": str(tmp_path / "demos")}

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=300, env=env)

    run = cli("place-demo", "add", str(demo_dir), "--child", "bowl", "--parent", "mug",
              "--name", "cli_bowl", "--motion", str(tmp_path / "motion.json"), "--world")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "bowl on mug, 100 points" in run.stdout
    assert (tmp_path / "demos" / "placements" / "cli_bowl.npz").exists()
    listed = cli("place-demo", "list")
    assert "cli_bowl" in listed.stdout and "bowl_on_mug" in listed.stdout, listed.stdout
    out = tmp_path / "place.json"
    run = cli("place", str(frame_dir), "--child", "bowl", "--parent", "mug",
              "--demonstration", "cli_bowl", "--json", str(out))  # fmt: skip
    assert run.returncode == 0, run.stderr
    from warpgrasp.results import PlaceResult

    result = PlaceResult.model_validate(json.loads(out.read_text()))
    assert result.demonstration == "cli_bowl"
    _check_centred_on_the_rim(scene, result)
    bad = cli("place-demo", "add", str(demo_dir), "--child", "bowl", "--parent", "mug",
              "--name", "x", "--child-pixel", "1,2,3")  # fmt: skip
    assert bad.returncode == 2 and "--child-pixel takes 2" in bad.stderr, bad.stderr
    assert cli("place-demo", "rm", "bowl_on_mug").returncode == 2  # bundled
    assert cli("place-demo", "rm", "cli_bowl").returncode == 0
    assert not (tmp_path / "demos" / "placements" / "cli_bowl.npz").exists()


def _bowl_set_on_mug(seed: int):
    """A rendered frame of a bowl already resting centred on a mug's rim."""
    from warpgrasp import synthetic

    rng = np.random.default_rng(seed)
    bowl, mug = synthetic.place_objects(["bowl", "mug"], rng)
    centre, top = _rim(mug.mesh)
    lift = np.eye(4)
    lift[:3, 3] = [*(centre - bowl.mesh.bounds.mean(0)[:2]), top - bowl.mesh.bounds[0, 2]]
    bowl.mesh.apply_transform(lift)
    bowl.pose = lift @ bowl.pose
    camera = synthetic.orbit_camera(centre, 0.75, 55.0, rng.uniform(0, 2 * np.pi))
    return synthetic.render([bowl, mug], synthetic.D435_640, camera, rng)


@pytest.fixture(scope="module")
def recorded_as_shown():
    """The bowl-on-mug frame and its recording, made once for the tests that read it (a
    recording runs four searches of both objects)."""
    from warpgrasp.pipelines.factory import build_pipeline, bundled_models
    from warpgrasp.pipelines.place_demonstrations import record_place_demonstration
    from warpgrasp.settings import Settings

    pipeline = build_pipeline(Settings(), bundled_models())
    placed = _bowl_set_on_mug(2)
    demo = record_place_demonstration(pipeline, placed.frame, "bowl", "mug", "as_shown")
    return pipeline, placed, demo


def test_a_placement_recorded_from_a_frame_of_the_placement_itself(recorded_as_shown):
    """No motion: the frame shows the bowl on the mug. Placing on that frame again moves the
    bowl little: measured 6.5 mm on the machine of 2026-12-15 and 15.3 mm on the slower Xeon
    of 2026-12-17 (same code, same frame: that CPU's rounding gives other fits, and the
    refinement then lifts the bowl 13 mm out of the fitted mug, whose top the bowl hides)."""
    from warpgrasp.results import PlaceRequest

    pipeline, placed, demo = recorded_as_shown
    assert demo.metadata["placed_in_frame"] and demo.num_points == 100
    assert len(demo.metadata["self_errors_mm"]) == 3  # the three searches, each reported
    pipeline.set_user_placements([demo])
    request = PlaceRequest(child="bowl", parent="mug", demonstration="as_shown")
    again = pipeline.place(placed.frame, request)
    bowl = again.child.mesh_trimesh()
    moved = bowl.vertices @ again.motion.as_array()[:3, :3].T + again.motion.as_array()[:3, 3]
    shift = np.linalg.norm(moved - bowl.vertices, axis=1).mean()
    assert shift < 0.03  # 2x the larger of the two measured


@pytest.mark.xfail(
    strict=True,
    reason="known defect: since the segmenter gives the table at an object's rim back "
    "(abcfc60) the self-check no longer tells this recording from a good one: best of three "
    "searches 3.4-4.3 mm over three draws of its clouds, the good recording of the tests above "
    "1.6-6.1 over five (before: 5.4-6.9 against 1.1-4.2)",
)
def test_a_recording_that_hides_the_parents_top_is_warned_about(recorded_as_shown):
    """The bowl hides the mug's top, so the mug is fitted poorly and the recording should say
    so: its self-error over the warning threshold (a bowl recorded this way was put 65 mm low
    on another mug; recorded from the frame before with its motion, on the rim: the tests
    above). Strict: when the self-check separates them again, this passes and fails the run,
    and the xfail goes."""
    _, _, demo = recorded_as_shown
    assert demo.metadata["self_error_mm"] > SELF_ERROR_WARN_MM and "warning" in demo.metadata
