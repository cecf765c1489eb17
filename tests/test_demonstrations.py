"""A user's one-shot demonstration, through the CLI and through HTTP, changes what /predict
returns: it is transferred to the other mug in the frame."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from warpgrasp.clients import Client
from warpgrasp.frames import encode_png
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.zoo.demos import demo_poses
from warpgrasp.synthetic import tabletop_scene

from .live_server import live_server

pytestmark = pytest.mark.e2e

EXE = shutil.which("warpgrasp") or str(Path(sys.executable).with_name("warpgrasp"))


@pytest.fixture(scope="module")
def two_mugs():
    scene = tabletop_scene(["mug", "mug"], seed=21, distance=0.75)
    obj = scene.objects[0]
    canon = obj.mesh.copy()
    canon.apply_transform(np.linalg.inv(obj.pose))  # back to the mug's own frame
    rim = demo_poses("mug", sample_surface(canon, 4000, seed=0))["rim"]
    gripper_cam = np.linalg.inv(scene.camera_pose) @ obj.pose @ rim
    ys, xs = np.nonzero(scene.masks == 0)
    box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
    return scene, gripper_cam, box


def demo_add(frame_dir: Path, pose_file: Path, name: str, folder: Path, box=None):
    """`warpgrasp demo add` of a mug, as a user types it."""
    args = [EXE, "demo", "add", str(frame_dir), "--class", "mug", "--gripper-pose", str(pose_file)]
    args += ["--name", name, "--dir", str(folder)]
    if box is not None:
        args += ["--box", ",".join(map(str, box))]
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


def frame_form(scene):
    f = scene.frame
    return (
        {
            "color": ("c.png", encode_png(f.color), "image/png"),
            "depth": ("d.png", encode_png(f.depth), "image/png"),
        },
        {"camera": json.dumps(f.camera.to_json())},
    )


def post_mug_demonstration(url, files, data, gripper_pose, name, box) -> httpx.Response:
    """POST /v1/demonstrations of the mug in ``box``, as a user's form sends it."""
    form = {"category": "mug", "gripper_pose": json.dumps(gripper_pose), "name": name}
    form["box"] = json.dumps(box)
    return httpx.post(f"{url}/v1/demonstrations", files=files, data={**data, **form}, timeout=120)


def test_demonstration_over_http_changes_predict(tmp_path: Path, two_mugs) -> None:
    scene, pose, box = two_mugs
    with live_server({"WARPGRASP_DEMONSTRATIONS_DIR": str(tmp_path / "demos")}) as url:
        files, data = frame_form(scene)
        before = httpx.post(f"{url}/predict", files=files, data=data, timeout=120).json()
        assert not any(g["source"] == "my_rim" for o in before["objects"] for g in o["grasps"])
        r = post_mug_demonstration(url, files, data, pose.tolist(), "my_rim", box)
        assert r.status_code == 201, r.text
        assert r.json()["name"] == "my_rim" and r.json()["held_points"] >= 12
        assert [
            d["name"] for d in httpx.get(f"{url}/v1/demonstrations").json()["demonstrations"]
        ] == ["my_rim"]
        dup = httpx.post(
            f"{url}/v1/demonstrations",
            files=files,
            timeout=60,
            data={
                **data,
                "category": "mug",
                "gripper_pose": json.dumps(pose.tolist()),
                "name": "my_rim",
            },
        )
        assert dup.status_code == 409
        # asked for mugs: the demonstrated mug's handle is hidden in this view, and by default
        # such a mug is named cup (as the annotated real frames accept; shape.py's handle cue)
        mugs_only = {**data, "options": json.dumps({"classes": ["mug"]})}
        after = httpx.post(f"{url}/predict", files=files, data=mugs_only, timeout=120).json()
        mugs = [o for o in after["objects"] if o["label"] == "mug"]
        assert len(mugs) == 2
        with_demo = [o for o in mugs if any(g["source"] == "my_rim" for g in o["grasps"])]
        assert len(with_demo) == 2  # the demonstration transfers to the other mug too
        for o in with_demo:
            assert o["grasps"][0]["source"] == "my_rim"  # and the user's demonstration ranks first
        assert httpx.delete(f"{url}/v1/demonstrations/my_rim").status_code == 200
        assert httpx.delete(f"{url}/v1/demonstrations/my_rim").status_code == 404
        gone = httpx.post(f"{url}/predict", files=files, data=data, timeout=120).json()
        assert not any(g["source"] == "my_rim" for o in gone["objects"] for g in o["grasps"])


def test_bad_demonstrations_are_refused(tmp_path: Path, two_mugs) -> None:
    scene, pose, box = two_mugs
    with live_server({"WARPGRASP_DEMONSTRATIONS_DIR": str(tmp_path / "d")}) as url:
        files, data = frame_form(scene)
        far = pose.copy()
        far[:3, 3] += [1.0, 0.0, 0.0]  # a metre away from any object
        cases = [
            (
                {
                    "category": "mug",
                    "gripper_pose": json.dumps(far.tolist()),
                    "name": "x",
                    "box": json.dumps(box),
                },
                "holds 0 points",
            ),
            (
                {"category": "teapot", "gripper_pose": json.dumps(pose.tolist()), "name": "x"},
                "no shape model",
            ),
            ({"category": "mug", "gripper_pose": "[[1, 0]]", "name": "x"}, "4x4"),
            # pose objects that say too little (each was a 500 or a reset connection)
            ({"category": "mug", "gripper_pose": "{}", "name": "x"}, "needs matrix"),
            (
                {"category": "mug", "gripper_pose": '{"matrix": [[1, 0, 0], [0]]}', "name": "x"},
                "numbers",
            ),
            ({"category": "mug", "gripper_pose": "not json", "name": "x"}, "not valid JSON"),
            (
                {"category": "mug", "gripper_pose": json.dumps(pose.tolist()), "name": "x"},
                "say which",
            ),
            (
                {
                    "category": "mug",
                    "gripper_pose": json.dumps(pose.tolist()),
                    "name": "../evil",
                    "box": json.dumps(box),
                },
                "name",
            ),
        ]
        for extra, message in cases:
            r = httpx.post(
                f"{url}/v1/demonstrations", files=files, data={**data, **extra}, timeout=120
            )
            assert r.status_code == 422, (extra, r.text)
            assert message in r.json()["detail"], (message, r.json())
            if "gripper_pose" in message or extra["gripper_pose"] in ("{}", "not json"):
                assert r.json()["field"] == "gripper_pose"
        assert httpx.get(f"{url}/v1/demonstrations").json()["demonstrations"] == []


def test_demonstration_through_the_cli(tmp_path: Path, two_mugs) -> None:
    scene, pose, box = two_mugs
    frame_dir = scene.frame.save(tmp_path / "frame")
    (tmp_path / "pose.json").write_text(json.dumps(pose.tolist()))
    demos = tmp_path / "demos"
    out = demo_add(frame_dir, tmp_path / "pose.json", "cli_rim", demos, box)
    assert out.returncode == 0, out.stderr
    assert (demos / "cli_rim.npz").is_file()
    listed = subprocess.run(
        [EXE, "demo", "list", "--dir", str(demos)], capture_output=True, text=True, timeout=60
    )
    assert "cli_rim" in listed.stdout
    # the service started on that folder transfers it
    with live_server({"WARPGRASP_DEMONSTRATIONS_DIR": str(demos)}) as url:
        files, data = frame_form(scene)
        res = httpx.post(f"{url}/predict", files=files, data=data, timeout=120).json()
        assert any(g["source"] == "cli_rim" for o in res["objects"] for g in o["grasps"])
    rm = subprocess.run(
        [EXE, "demo", "rm", "cli_rim", "--dir", str(demos)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert rm.returncode == 0 and not (demos / "cli_rim.npz").exists()
    bad = subprocess.run(
        [EXE, "demo", "rm", "cli_rim", "--dir", str(demos)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "no demonstration" in bad.stderr


def test_a_grasp_pose_from_predict_teaches_a_demonstration_over_http_and_the_cli(
    tmp_path: Path, two_mugs
) -> None:
    """The Pose object of a /predict answer goes back as it is: POST /v1/demonstrations and
    `warpgrasp demo add` take it, and the demonstration it records ranks first on the object."""
    scene, _, box = two_mugs
    with live_server({"WARPGRASP_DEMONSTRATIONS_DIR": str(tmp_path / "demos")}) as url:
        files, data = frame_form(scene)
        # asked for mugs: the first mug's handle is hidden in this view, and by default such a
        # mug is named cup, whose grasps a mug demonstration does not reach
        mugs_only = {**data, "options": json.dumps({"classes": ["mug"]})}
        before = httpx.post(f"{url}/predict", files=files, data=mugs_only, timeout=120).json()
        x0, _, x1, _ = box
        mine = max(  # the predicted object over the first mug
            before["objects"],
            key=lambda o: min(o["box_xyxy"][2], x1) - max(o["box_xyxy"][0], x0),
        )
        grasp_pose = mine["grasps"][0]["pose"]  # {"matrix", "position", "quaternion_xyzw"}
        r = post_mug_demonstration(url, files, data, grasp_pose, "from_predict", box)
        assert r.status_code == 201, r.text
        after = httpx.post(f"{url}/predict", files=files, data=mugs_only, timeout=120).json()
        same = [o for o in after["objects"] if o["box_xyxy"] == mine["box_xyxy"]]
        assert same and same[0]["grasps"][0]["source"] == "from_predict"
        # the SDK takes the result's Pose model itself, and lists and deletes by name
        with Client(url, timeout=120) as client:
            res = client.predict(scene.frame, include_mesh=False, classes=["mug"])
            obj = next(o for o in res.objects if o.box_xyxy == mine["box_xyxy"])
            added = client.add_demonstration(
                scene.frame,
                category="mug",
                gripper_pose=obj.grasps[0].pose,
                name="sdk_from_predict",
                box=box,
            )
            assert added["name"] == "sdk_from_predict" and added["category"] == "mug"
            names = {d["name"] for d in client.demonstrations()}
            assert names == {"from_predict", "sdk_from_predict"}
            client.delete_demonstration("sdk_from_predict")
            assert {d["name"] for d in client.demonstrations()} == {"from_predict"}
    frame_dir = scene.frame.save(tmp_path / "frame")
    (tmp_path / "pose.json").write_text(json.dumps(grasp_pose))
    out = demo_add(
        frame_dir, tmp_path / "pose.json", "cli_from_predict", tmp_path / "cli_demos", box
    )
    assert out.returncode == 0, out.stderr
    (tmp_path / "bad.json").write_text("{}")
    bad = demo_add(frame_dir, tmp_path / "bad.json", "bad", tmp_path / "cli_demos")
    assert bad.returncode == 2 and "--gripper-pose: needs matrix" in bad.stderr


def test_a_failed_self_check_is_recorded_as_unknown_not_infinity(two_mugs, monkeypatch) -> None:
    """When the second fit cannot carry the demonstration, its self-error has no finite value:
    it is recorded as None (JSON null; infinity is no JSON), ranked as the worst self-error."""
    import warpgrasp.pipelines.demonstrations as demos_module
    from warpgrasp.models.zoo import available, load_model
    from warpgrasp.pipelines.grasp import WORST_SELF_ERROR_MM, self_error_mm
    from warpgrasp.pipelines.predict import Pipeline

    scene, pose, box = two_mugs
    monkeypatch.setattr(demos_module, "transfer", lambda *a, **k: None)
    pipeline = Pipeline({n: load_model(n) for n in available()})
    demo = demos_module.record_demonstration(
        pipeline, scene.frame, "mug", pose, "unchecked", tuple(map(float, box))
    )
    assert demo.metadata["self_error_mm"] is None
    json.dumps(demo.metadata, allow_nan=False)  # strict JSON: raises on inf or nan
    assert self_error_mm(demo.metadata) == WORST_SELF_ERROR_MM
    assert self_error_mm({"self_error_mm": float("inf")}) == WORST_SELF_ERROR_MM
    assert self_error_mm({"self_error_mm": 3.5}) == 3.5
