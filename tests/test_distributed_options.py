"""The Ray commands' options and the seams they plug into, without a cluster (fast tier): flag
errors name the flag, the deployment is configured as the README says, and a replay given
processors (how Ray actors plug in) keeps the replay's contract. tests/test_ray.py runs them on
a real cluster."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from warpgrasp.cli import main
from warpgrasp.distributed.serving import ServeOptions, parse_autoscale
from warpgrasp.pipelines.replay import FrameSource, Replay, error_line
from warpgrasp.settings import Settings


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["serve", "--replicas", "2"], "--replicas needs --ray"),
        (["serve", "--autoscale", "1:2"], "--autoscale needs --ray"),
        (["serve", "--replica-cpus", "2"], "--replica-cpus needs --ray"),
        (["serve", "--address", "auto"], "--address needs --ray"),
    ],
)
def test_ray_flags_without_ray_are_refused(argv, flag, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(argv) == 2
    assert flag in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"replicas": 0}, "--replicas must be at least 1"),
        ({"autoscale": (3, 1)}, "--autoscale MIN:MAX"),
        ({"autoscale": (0, 0)}, "--autoscale MIN:MAX"),
        ({"replica_cpus": 0}, "--replica-cpus must be positive"),
    ],
)
def test_bad_serve_options_name_the_flag(kwargs, message) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        ServeOptions(**kwargs)


def test_autoscale_text() -> None:
    assert parse_autoscale("1:4") == (1, 4)
    for bad in ("4", "a:b", "1:2:3", ""):
        with pytest.raises(ValueError, match="MIN:MAX"):
            parse_autoscale(bad)
    assert ServeOptions(replica_cpus=2.5).torch_threads == 2
    assert ServeOptions(replica_cpus=0.5).torch_threads == 1


def test_the_deployment_runs_one_frame_per_replica_behind_a_bounded_queue() -> None:
    pytest.importorskip("ray", reason="Ray is not installed: pip install 'warpgrasp[ray]'")
    from warpgrasp.distributed.serving import deployment_app

    settings = Settings(queue_size=3)
    app = deployment_app(settings, ServeOptions(replicas=2, replica_cpus=1.5, retry_after_s=4))
    dep = app._bound_deployment  # Serve's Application has no public view of its deployment
    assert dep.num_replicas == 2
    assert dep.max_ongoing_requests == 1
    assert dep.max_queued_requests == 3
    assert dep.backpressure_config.status_code == 503
    assert dep.backpressure_config.retry_after_s == 4
    assert dep.ray_actor_options["num_cpus"] == 1.5
    # what the replica is built from: the driver's settings (no environment on other nodes)
    settings_json, threads = dep.init_args
    assert Settings.model_validate_json(settings_json) == settings and threads == 1

    auto = deployment_app(settings, ServeOptions(autoscale=(1, 4)))._bound_deployment
    scaling = auto._deployment_config.autoscaling_config
    assert (scaling.min_replicas, scaling.max_replicas) == (1, 4)


@pytest.mark.slow
def test_a_replay_on_processors_records_their_lines_and_their_failures(tmp_path) -> None:
    """Processors stand where Ray actors do: each line they return is written once, a frame a
    processor could not run (a dead worker) is an error line, and the batch goes on."""
    from tests.test_replay import make_frames

    make_frames(tmp_path / "in", 3)
    seen: list[str] = []

    def processor(src: FrameSource) -> dict:
        seen.append(src.frame_id)
        if src.frame_id == "f01":
            return error_line(src.frame_id, "its Ray worker died while running it", 0.5)
        src.load()  # a worker loads its own frame from the (shared) input
        return {"frame_id": src.frame_id, "status": "ok", "error": None, "seconds": 0.1,
                "result": {"objects": []}, "meshes": {}}  # fmt: skip

    out = tmp_path / "out"
    summary = Replay(tmp_path / "in", out, [], processors=[processor]).run()
    assert sorted(seen) == ["f00", "f01", "f02"]
    assert (summary.ok, summary.errors, summary.complete) == (2, 1, True)
    lines = [json.loads(t) for t in (out / "results.jsonl").read_text().splitlines()]
    assert [ln["status"] for ln in lines] == ["ok", "error", "ok"]
    assert lines[1]["error"] == "its Ray worker died while running it"
    again = Replay(tmp_path / "in", out, [], processors=[processor]).run()
    assert again.skipped == 3 and len(seen) == 3  # recorded frames are not run again


def test_a_replay_needs_a_predictor_or_a_processor(tmp_path: Path) -> None:
    from warpgrasp.pipelines.replay import ReplayError

    with pytest.raises(ReplayError, match="at least one predictor"):
        Replay(tmp_path, tmp_path / "out", [])


@pytest.mark.parametrize("command", ["serve", "replay"])
def test_without_ray_the_ray_commands_say_how_to_install_it(
    command, tmp_path, monkeypatch, capsys
) -> None:  # type: ignore[no-untyped-def]
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    monkeypatch.setenv("WARPGRASP_DEMONSTRATIONS_DIR", str(tmp_path / "demos"))
    from tests.test_replay import make_frames

    if command == "replay":
        make_frames(tmp_path / "in", 1)
        argv = ["replay", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--ray"]
    else:
        argv = ["serve", "--ray"]
    assert main(argv) == 2
    assert "pip install 'warpgrasp[ray]'" in capsys.readouterr().err


def test_serve_ray_on_a_port_in_use_says_so_before_starting_ray(capsys) -> None:  # type: ignore[no-untyped-def]
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", "--ray", "--port", str(port)]) == 2
    assert f"--port {port}: 127.0.0.1:{port} is already in use" in capsys.readouterr().err
