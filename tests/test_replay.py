"""Batch replay over real files: saved-frame folders, a RealSense recording, a real server;
resume after a kill, a corrupt frame in the middle, and output that never lands in the input."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.live_server import live_server
from warpgrasp.cli import main
from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.replay import ReplayError, read_results
from warpgrasp.synthetic import tabletop_scene

# runs the real pipeline on several frames (and, for some tests, servers and subprocesses)
pytestmark = pytest.mark.slow

EXE = str(Path(sys.executable).with_name("warpgrasp"))
CLASSES = "box,can"  # keeps naming to two candidates: the tests are about replay, not naming


def make_frames(folder: Path, n: int) -> list[RGBDFrame]:
    frames = []
    for i in range(n):
        scene = tabletop_scene(["box", "can"], seed=100 + i, distance=0.7)
        frame = RGBDFrame(scene.frame.color, scene.frame.depth, scene.frame.camera, f"f{i:02d}")
        frame.save(folder / f"f{i:02d}")
        frames.append(frame)
    return frames


def lines(out: Path) -> list[dict]:
    return [json.loads(t) for t in (out / "results.jsonl").read_text().splitlines()]


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in folder.rglob("*")
    }


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    make_frames(folder, 3)
    return folder


@pytest.fixture(scope="module")
def replayed(frames_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "out"
    before = snapshot(frames_dir)
    assert main(["replay", str(frames_dir), "--out", str(out), "--classes", CLASSES]) == 0
    assert snapshot(frames_dir) == before, "replay wrote into its input"
    return out


def test_replay_of_saved_frames_writes_lines_meshes_views_and_summary(replayed) -> None:
    got = lines(replayed)
    assert [ln["frame_id"] for ln in got] == ["f00", "f01", "f02"]
    for ln in got:
        assert ln["status"] == "ok" and ln["error"] is None and ln["seconds"] > 0
        objects = ln["result"]["objects"]
        assert len(objects) == 2, [o["label"] for o in objects]  # the box and the can
        assert {o["label"] for o in objects} <= {"box", "can", "unknown"}
        for obj in objects:
            mesh = trimesh.load(replayed / ln["meshes"][str(obj["id"])], force="mesh")
            extent = mesh.extents.max()
            assert 0.02 < extent < 0.4, extent  # a tabletop object in metres, not a stub
            assert obj["mesh"] is None  # geometry lives in the files, the line keeps numbers
        assert (replayed / "views" / f"{ln['frame_id']}.html").is_file()
        assert (replayed / "views" / f"{ln['frame_id']}.jpg").is_file()
    summary = json.loads((replayed / "summary.json").read_text())
    assert summary["frames"] == 3 and summary["ok"] == 3 and summary["errors"] == 0
    assert summary["complete"] is True and summary["interrupted"] is False
    assert summary["objects"] == 6 == sum(summary["objects_per_label"].values())
    assert 0 < summary["latency_s"]["p50"] <= summary["latency_s"]["max"]
    index = (replayed / "index.html").read_text()
    assert index.count('class="tile"') == 3 and "views/f01.html" in index
    assert (replayed / "plotly.min.js").stat().st_size > 1_000_000  # bundled, no CDN
    page = (replayed / "views" / "f00.html").read_text()
    assert re.findall(r'<script src="([^"]*)"', page) == ["../plotly.min.js"]
    assert "http://" not in page and "https://" not in page.split("<script>")[-1]


def test_second_run_skips_recorded_frames_and_changed_options_are_refused(
    frames_dir, replayed
) -> None:
    before = (replayed / "results.jsonl").read_bytes()
    assert main(["replay", str(frames_dir), "--out", str(replayed), "--classes", CLASSES]) == 0
    assert (replayed / "results.jsonl").read_bytes() == before
    summary = json.loads((replayed / "summary.json").read_text())
    assert summary["this_run"] == {**summary["this_run"], "processed": 0, "skipped": 3}
    with pytest.raises(ReplayError, match="classes"):
        from warpgrasp.pipelines.replay import Replay, ReplayConfig

        Replay(frames_dir, replayed, [lambda f, o: None], ReplayConfig(classes=["mug"])).run()


def test_output_inside_the_input_is_refused(frames_dir, capsys) -> None:
    assert main(["replay", str(frames_dir), "--out", str(frames_dir / "out")]) == 2
    assert "inside INPUT" in capsys.readouterr().err
    assert not (frames_dir / "out").exists()


def test_a_corrupt_frame_is_recorded_and_the_batch_goes_on(tmp_path, capsys) -> None:
    make_frames(tmp_path / "in", 3)
    depth = tmp_path / "in" / "f01" / "depth.png"
    depth.write_bytes(depth.read_bytes()[:200])  # truncated PNG
    out = tmp_path / "out"
    code = main(
        ["replay", str(tmp_path / "in"), "--out", str(out), "--classes", CLASSES, "--no-views"]
    )
    assert code == 1  # some frames failed: scripts notice
    got = {ln["frame_id"]: ln for ln in lines(out)}
    assert got["f00"]["status"] == got["f02"]["status"] == "ok"
    assert got["f01"]["status"] == "error" and got["f01"]["result"] is None
    assert "depth" in got["f01"]["error"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["errors"] == 1 and summary["failures"][0]["frame_id"] == "f01"
    assert "failed f01" in capsys.readouterr().err
    assert not (out / "meshes" / "f01").exists()  # nothing partial for the failed frame
    # once fixed, --retry-errors redoes only that frame
    RGBDFrame.load(tmp_path / "in" / "f00").save(tmp_path / "in" / "f01")
    assert main(
        ["replay", str(tmp_path / "in"), "--out", str(out), "--classes", CLASSES, "--no-views",
         "--retry-errors"]
    ) == 0  # fmt: skip
    assert len(lines(out)) == 4
    assert read_results(out / "results.jsonl")["f01"]["status"] == "ok"


def test_resume_after_a_kill_gives_complete_unduplicated_lines(tmp_path) -> None:
    make_frames(tmp_path / "in", 4)
    out = tmp_path / "out"
    cmd = [EXE, "replay", str(tmp_path / "in"), "--out", str(out), "--classes", CLASSES,
           "--meshes", "ply"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 240
    while not (results.is_file() and results.read_text().count("\n") >= 1):
        assert proc.poll() is None, "replay ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.wait()
    first = lines(out)
    assert 1 <= len(first) < 4
    with results.open("a") as f:
        f.write('{"frame_id": "f03", "status": "o')  # a torn line, as a kill mid-write leaves
    assert subprocess.run(cmd, capture_output=True, timeout=300).returncode == 0
    got = lines(out)
    assert [ln["frame_id"] for ln in got][: len(first)] == [ln["frame_id"] for ln in first]
    assert sorted(ln["frame_id"] for ln in got) == ["f00", "f01", "f02", "f03"]
    assert all(ln["status"] == "ok" for ln in got)
    for ln in got:
        for rel in ln["meshes"].values():
            assert trimesh.load(out / rel, force="mesh").vertices.shape[0] > 10
    assert not list(out.rglob("*.partial"))


def test_sigterm_stops_cleanly_and_marks_the_summary_incomplete(tmp_path) -> None:
    make_frames(tmp_path / "in", 4)
    out = tmp_path / "out"
    cmd = [EXE, "replay", str(tmp_path / "in"), "--out", str(out), "--classes", CLASSES,
           "--no-views"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (out / "results.jsonl").is_file():
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "resume" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["interrupted"] is True
    got = lines(out)  # every line parses: nothing torn
    assert len(got) < 4 and len({ln["frame_id"] for ln in got}) == len(got)


def test_replay_against_a_real_server_matches_in_process(frames_dir, replayed, tmp_path) -> None:
    local = {ln["frame_id"]: ln["result"] for ln in lines(replayed)}
    with live_server() as url:
        out = tmp_path / "remote"
        args = ["replay", str(frames_dir), "--out", str(out), "--classes", CLASSES]
        assert main([*args, "--server", url, "--workers", "2"]) == 0
    remote = {ln["frame_id"]: ln["result"] for ln in lines(out)}
    assert sorted(remote) == sorted(local)
    for fid, res in remote.items():
        a, b = local[fid]["objects"], res["objects"]
        assert [o["label"] for o in a] == [o["label"] for o in b]
        for oa, ob in zip(a, b, strict=True):
            delta = np.subtract(oa["pose"]["position"], ob["pose"]["position"])
            assert np.linalg.norm(delta) < 1e-3
    assert json.loads((out / "summary.json").read_text())["source"] == f"server {url}"


def test_a_realsense_recording_replays_to_the_same_results_as_its_folder(
    frames_dir, replayed, tmp_path
) -> None:
    pytest.importorskip("pyrealsense2", reason="pip install 'warpgrasp[realsense]'")
    from warpgrasp.clients.realsense import iter_recording, write_recording

    frames = [RGBDFrame.load(d) for d in sorted(frames_dir.iterdir())]
    rec = write_recording(frames, tmp_path / "scene.db3")
    played = list(iter_recording(rec))
    assert [f.frame_id for f in played] == ["scene_000000", "scene_000001", "scene_000002"]
    for a, b in zip(frames, played, strict=True):  # the recording carries the frames exactly
        assert np.array_equal(a.color, b.color) and np.array_equal(a.depth, b.depth)
        assert a.camera.matrix.tolist() == b.camera.matrix.tolist()
        assert a.camera.depth_scale == b.camera.depth_scale  # 0.001, not its float32
    out = tmp_path / "out"
    assert main(["replay", str(rec), "--out", str(out), "--classes", CLASSES]) == 0
    bag_lines, folder_lines = lines(out), lines(replayed)
    # every frame of the recording, whatever the replay's pace (a slow consumer once lost the
    # first frame: see iter_recording)
    assert sorted(ln["frame_id"] for ln in bag_lines) == [f.frame_id for f in played]
    for lb, lf in zip(bag_lines, folder_lines, strict=True):
        a, b = lf["result"]["objects"], lb["result"]["objects"]
        assert [o["label"] for o in a] == [o["label"] for o in b]
        for oa, ob in zip(a, b, strict=True):  # the same pixels and camera: the same answer
            assert np.allclose(oa["pose"]["position"], ob["pose"]["position"], atol=1e-6)
            assert oa["fit"]["loss"] == pytest.approx(ob["fit"]["loss"], rel=1e-6)
            ma, mb = lf["meshes"][str(oa["id"])], lb["meshes"][str(ob["id"])]
            va = trimesh.load(replayed / ma, force="mesh").vertices
            vb = trimesh.load(out / mb, force="mesh").vertices
            assert np.abs(va - vb).max() < 1e-6
            assert len(oa["grasps"]) == len(ob["grasps"])
    assert not list(tmp_path.glob("*.bag"))  # we record .db3; see warpgrasp.clients.realsense


def test_record_without_a_camera_says_so_and_fails(tmp_path, capsys) -> None:
    rs = pytest.importorskip("pyrealsense2", reason="pip install 'warpgrasp[realsense]'")
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    assert main(["record", "--out", str(tmp_path / "cap"), "--count", "2"]) == 2
    assert "no RealSense camera found" in capsys.readouterr().err
    assert not list(tmp_path.glob("cap/frame_*"))  # nothing half-captured left behind


@pytest.mark.shared_data
def test_replay_of_a_real_frame(shared_data, tmp_path) -> None:
    src = shared_data / "frames" / "tabletop_04"
    out = tmp_path / "out"
    assert main(["replay", str(src), "--out", str(out), "--meshes", "none"]) == 0
    (line,) = lines(out)
    assert line["frame_id"] == "tabletop_04" and line["status"] == "ok"
    # the four objects on the table, and at most one more (measured: the clutter segmenter
    # cuts the lego brick's front end from its top; each annotated object alone in its mask
    # is checked by test_segmentation's real-frame test)
    assert 4 <= len(line["result"]["objects"]) <= 5, len(line["result"]["objects"])
    assert os.path.getsize(out / "views" / "tabletop_04.html") > 10_000
