"""Replay's bookkeeping on a stub predictor (fast tier): output names that cannot collide, and a
failing frame recorded while the batch goes on. The real pipeline's replay is test_replay.py."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
import trimesh

from warpgrasp.frames import CameraIntrinsics, RGBDFrame
from warpgrasp.pipelines.replay import Replay, ReplayConfig, output_name
from warpgrasp.results import FitInfo, Mesh, ObjectResult, Pose, PredictResult

CAMERA = CameraIntrinsics(32, 24, 30.0, 30.0, 16.0, 12.0, 0.001)


def save_frame(folder: Path, value: int) -> None:
    color = np.full((24, 32, 3), value, np.uint8)
    RGBDFrame(color, np.full((24, 32), 600, np.uint16), CAMERA).save(folder)


def box_of(size_m: float) -> ObjectResult:
    box = trimesh.creation.box(extents=[size_m] * 3)
    return ObjectResult(
        id=0,
        label="box/with slash",
        score=0.9,
        num_points=10,
        pose=Pose.from_matrix(np.eye(4)),
        scale=[1.0, 1.0, 1.0],
        latent=[],
        fit=FitInfo(loss=0.0, model="box", mode="upright", observed_chamfer_mm=1.0, seconds=0.0),
        mesh=Mesh(vertices=box.vertices.tolist(), faces=box.faces.tolist()),
    )


def stub_predict(frame: RGBDFrame, options) -> PredictResult:
    """One box whose size encodes the frame (its colour value), so files can be told apart."""
    value = int(frame.color[0, 0, 0])
    if value == 99:
        raise RuntimeError("this frame fails")
    return PredictResult(frame_id="x", objects=[box_of(value / 1000)])


def test_frame_ids_that_sanitise_alike_get_their_own_files(tmp_path) -> None:
    ids = ["a b", "a_b", "A_b", "a?b", "ünï", "x" * 150]
    inp = tmp_path / "in"
    for k, frame_id in enumerate(ids):
        save_frame(inp / frame_id, 10 + k)
    out = tmp_path / "out"
    summary = Replay(inp, out, [stub_predict], ReplayConfig(meshes="ply")).run()
    assert summary.ok == len(ids) and summary.complete
    names = {output_name(i) for i in ids}
    assert len(names) == len(ids) and len({n.lower() for n in names}) == len(ids)
    assert output_name("a_b") == "a_b" and output_name("a b").startswith("a_b~")
    got = [json.loads(t) for t in (out / "results.jsonl").read_text().splitlines()]
    for line in got:
        k = ids.index(line["frame_id"])
        mesh = trimesh.load(out / line["meshes"]["0"])
        np.testing.assert_allclose(mesh.extents, [(10 + k) / 1000] * 3, atol=1e-6)  # its own
        name = output_name(line["frame_id"])
        assert (out / "views" / f"{name}.html").is_file()
        assert (out / "views" / f"{name}.jpg").is_file()
        assert "/" not in name and len(name) <= 71
    assert len(list((out / "views").glob("*.html"))) == len(ids)
    index = (out / "index.html").read_text()
    assert all(f"views/{output_name(i)}.html" in index for i in ids)


def test_a_failing_frame_is_recorded_and_the_others_complete(tmp_path) -> None:
    inp = tmp_path / "in"
    for k, value in enumerate([10, 99, 12]):
        save_frame(inp / f"f{k}", value)
    out = tmp_path / "out"
    summary = Replay(inp, out, [stub_predict], ReplayConfig(meshes="glb")).run()
    assert (summary.ok, summary.errors, summary.complete) == (2, 1, True)
    index = (out / "index.html").read_text()
    assert "this frame fails" in index and index.count('class="tile"') == 2  # 2 ok tiles
    got = {json.loads(t)["frame_id"]: json.loads(t) for t in (out / "results.jsonl").open()}
    assert got["f1"]["status"] == "error" and "this frame fails" in got["f1"]["error"]
    assert got["f1"]["result"] is None
    assert got["f0"]["status"] == got["f2"]["status"] == "ok"
    assert not (out / "meshes" / "f1").exists() and not (out / "views" / "f1.html").exists()


def test_the_summary_names_the_failed_frame_and_no_meshes_means_none_are_asked_for(
    tmp_path,
) -> None:
    inp = tmp_path / "in"
    for k, value in enumerate([10, 99]):
        save_frame(inp / f"f{k}", value)
    asked: list = []

    def predict(frame, options):
        asked.append(options)
        return stub_predict(frame, options)

    out = tmp_path / "out"
    Replay(inp, out, [predict], ReplayConfig(meshes="none", views=False)).run()
    assert asked and all(not o.include_mesh and not o.include_mask for o in asked)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == [{"frame_id": "f1", "error": summary["failures"][0]["error"]}]
    assert "this frame fails" in summary["failures"][0]["error"]
    assert not (out / "meshes").exists()


@pytest.mark.parametrize("frame_id", ["", ".", "..", ".hidden", "CON", "a" * 101])
def test_awkward_ids_still_get_plain_distinct_names(frame_id) -> None:
    name = output_name(frame_id)
    assert name and not name.startswith(".") and "/" not in name
    assert name != output_name(frame_id + "x")


def test_in_process_workers_each_run_a_pipeline_built_on_their_own_thread(
    tmp_path, monkeypatch
) -> None:
    """`replay --workers N` in-process: each replay thread builds its own pipeline the first
    time it runs a frame and runs every later frame on it (a pipeline run from another thread
    than the one that built it ran every frame slower); the models are loaded once."""
    import threading

    import warpgrasp.pipelines.factory as factory
    from warpgrasp.cli import _per_thread_predictor
    from warpgrasp.settings import Settings

    built: list[int] = []
    ran: list[tuple[int, int]] = []  # (pipeline's build thread, thread that ran the frame)
    loads: list[int] = []

    class ThreadPipeline:
        def __init__(self) -> None:
            self.thread = threading.get_ident()
            built.append(self.thread)

        def predict(self, frame, options):  # type: ignore[no-untyped-def]
            ran.append((self.thread, threading.get_ident()))
            return stub_predict(frame, options)

    monkeypatch.setattr(factory, "bundled_models", lambda: loads.append(1) or {})
    monkeypatch.setattr(factory, "build_pipeline", lambda s, m, d: ThreadPipeline())
    inp = tmp_path / "in"
    for i in range(6):
        save_frame(inp / f"f{i}", 10 + i)
    fns = [_per_thread_predictor(Settings(), 2)] * 2
    summary = Replay(inp, tmp_path / "out", fns, ReplayConfig(meshes="none", views=False)).run()
    assert summary.ok == 6 and len(ran) == 6
    assert all(build == run for build, run in ran)
    assert 1 <= len(built) <= 2 and len(set(built)) == len(built)  # one per thread at most
    assert loads == [1]


def test_ctrl_c_stops_the_run_even_when_its_keyboardinterrupt_is_swallowed(tmp_path) -> None:
    """The KeyboardInterrupt of a Ctrl-C can surface inside code that drops it (a finaliser,
    a library's broad except): the run still stops after the frame in flight, marked so."""
    inp = tmp_path / "in"
    for k in range(6):
        save_frame(inp / f"f{k}", 10 + k)

    def swallowing_progress(done: int, total, summary) -> None:
        if done == 2:
            try:
                signal.raise_signal(signal.SIGINT)  # the handler runs here, on the main thread
            except KeyboardInterrupt:
                pass  # ...and its exception goes nowhere

    out = tmp_path / "out"
    config = ReplayConfig(meshes="none", views=False)
    summary = Replay(inp, out, [stub_predict], config).run(swallowing_progress)
    assert summary.interrupted and not summary.complete
    assert summary.ok == 2  # nothing taken after the stop
    assert json.loads((out / "summary.json").read_text())["complete"] is False
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
