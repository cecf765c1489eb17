"""Scale-out on a real Ray cluster of two nodes in this test session (``ray.cluster_utils``):
``warpgrasp serve --ray`` answers as the plain service does, sheds overload with 503s only and
survives a killed replica; ``warpgrasp replay --ray`` writes what the in-process replay writes
and, killed halfway and rerun, records every frame exactly once. No mocks: every wait is bounded,
so a broken cluster fails a test instead of hanging the suite."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.live_server import free_port
from tests.test_replay import lines, make_frames
from warpgrasp.cli import main
from warpgrasp.frames import RGBDFrame, encode_png
from warpgrasp.pipelines.factory import load_pipeline
from warpgrasp.results import PredictOptions
from warpgrasp.settings import Settings
from warpgrasp.synthetic import tabletop_scene

ray = pytest.importorskip(
    "ray", reason="Ray is not installed: pip install 'warpgrasp[ray]' (make test installs it)"
)
from ray import serve  # noqa: E402
from ray.cluster_utils import Cluster  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

EXE = str(Path(sys.executable).with_name("warpgrasp"))
CLASSES = "box,can"
# declared CPUs, more than the machine's 2 cores: two 1-CPU replicas and two 1-CPU replay
# workers fit at once (the tests check behaviour, not speed; bench/ray_scaling.py measures)
NODE_CPUS = 2
OBJECT_STORE = 200 * 1024 * 1024
KEY = "ray-test-key"
AUTH = {"Authorization": f"Bearer {KEY}"}


def wait_until(condition, timeout: float, what: str, step: float = 0.25):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"{what}: not within {timeout:.0f} s")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):  # type: ignore[no-untyped-def]
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    c = Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": NODE_CPUS,
            "object_store_memory": OBJECT_STORE,
            "include_dashboard": False,
        },
    )
    c.add_node(num_cpus=NODE_CPUS, object_store_memory=OBJECT_STORE)
    ray.init(address=c.address, log_to_driver=False)
    try:
        c.wait_for_nodes(timeout=60)
        yield c
    finally:
        ray.shutdown()
        c.shutdown()


@pytest.fixture(scope="module")
def served(cluster, tmp_path_factory):  # type: ignore[no-untyped-def]
    """``warpgrasp serve --ray`` (the CLI, in its own process) with two replicas on the test
    cluster; stopped with SIGTERM at the end, which must remove the app."""
    port = free_port()
    env = {
        **os.environ,
        "WARPGRASP_DEMONSTRATIONS_DIR": str(tmp_path_factory.mktemp("demos")),
        "WARPGRASP_QUEUE_SIZE": "1",
        "WARPGRASP_API_KEY": KEY,
    }
    cmd = [EXE, "serve", "--ray", "--address", cluster.address, "--replicas", "2"]
    proc = subprocess.Popen(
        [*cmd, "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        assert proc.poll() is None, f"serve --ray exited: {proc.stdout.read()}"  # type: ignore[union-attr]
        try:
            return httpx.get(f"{url}/readyz", headers=AUTH, timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_until(ready, 120, "serve --ray ready")
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()


def post_frame(url: str, frame: RGBDFrame, timeout: float = 60) -> httpx.Response:
    form = {
        "color": ("c.png", encode_png(frame.color), "image/png"),
        "depth": ("d.png", encode_png(frame.depth), "image/png"),
    }
    data = {"camera": json.dumps(frame.camera.to_json()), "options": '{"classes": ["box"]}'}
    return httpx.post(f"{url}/predict", files=form, data=data, headers=AUTH, timeout=timeout)


def replica_actors() -> list:  # type: ignore[type-arg]
    names = [
        a["name"]
        for a in ray.util.list_named_actors(all_namespaces=True)
        if a["name"].startswith("SERVE_REPLICA::")
    ]
    return [ray.get_actor(n, namespace="serve") for n in names]


def running_replicas() -> int:
    app = serve.status().applications.get("warpgrasp")
    if app is None:
        return 0
    return int(app.deployments["warpgrasp"].replica_states.get("RUNNING", 0))


def test_serve_round_trip_equals_in_process_answer(served) -> None:  # type: ignore[no-untyped-def]
    url, _ = served
    scene = tabletop_scene(["box", "can"], seed=7, distance=0.7)
    options = {"classes": ["box", "can"]}
    from warpgrasp.clients.sdk import Client

    with Client(url, api_key=KEY, timeout=120) as client:
        remote = client.predict(scene.frame, **options)
    # the API key holds behind Serve's proxy as it does on the plain server
    assert httpx.get(f"{url}/v1/models", timeout=30).status_code == 401
    assert httpx.get(f"{url}/healthz", timeout=30).status_code == 200
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a one-CPU replica (see the replay test below)
    try:
        _, pipeline = load_pipeline(Settings())
        local = pipeline.predict(scene.frame, PredictOptions(**options))
    finally:
        torch.set_num_threads(threads)

    assert [o.label for o in remote.objects] == [o.label for o in local.objects]
    assert len(remote.objects) == 2
    for a, b in zip(remote.objects, local.objects, strict=True):
        ta = np.array(a.pose.matrix)[:3, 3]
        tb = np.array(b.pose.matrix)[:3, 3]
        assert np.linalg.norm(ta - tb) < 1e-3  # 1 mm
        assert len(a.grasps) == len(b.grasps)
    # the two replicas run on the cluster's two nodes (Serve spreads them)
    nodes = {
        ray.get(actor.__ray_call__.remote(lambda self: ray.get_runtime_context().get_node_id()))
        for actor in replica_actors()
    }
    assert len(nodes) == 2


def test_overload_is_answered_with_503_and_retry_after_only(served) -> None:  # type: ignore[no-untyped-def]
    url, _ = served
    frame = tabletop_scene(["box"], seed=3, distance=0.7).frame
    # two replicas each take one frame and the queue one more: of 8 at once, most are refused
    with cf.ThreadPoolExecutor(8) as pool:
        responses = list(pool.map(lambda _: post_frame(url, frame, timeout=120), range(8)))
    codes = sorted(r.status_code for r in responses)
    assert set(codes) <= {200, 503}, codes
    assert codes.count(200) >= 2 and codes.count(503) >= 1, codes
    for r in responses:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1
            # Serve's own refusal: a plain-text message (the SDK shows it as the error's detail)
            assert r.headers["content-type"].startswith("text/plain") and r.text.strip()


def test_a_killed_replica_is_replaced_and_later_requests_succeed(served) -> None:  # type: ignore[no-untyped-def]
    url, _ = served
    frame = tabletop_scene(["box"], seed=4, distance=0.7).frame
    victim = replica_actors()[0]
    with cf.ThreadPoolExecutor(1) as pool:
        in_flight = pool.submit(post_frame, url, frame, 120)
        time.sleep(0.3)
        ray.kill(victim, no_restart=True)
        first = in_flight.result(timeout=120)
    assert first.status_code in (200, 500, 503)  # the frame on the killed replica may be lost
    wait_until(lambda: running_replicas() == 2 and len(replica_actors()) == 2, 120, "replaced")
    for _ in range(3):
        r = post_frame(url, frame, timeout=120)
        assert r.status_code == 200, r.text
    metrics = httpx.get(f"{url}/metrics", headers=AUTH, timeout=30).text
    assert "warpgrasp_replica_info{" in metrics  # each replica says whose figures these are


def replay_input(folder: Path, shared: Path | None) -> list[str]:
    """The frames both replays get: the real frames of ../shared/data/frames (rendered ones
    where it is absent) and one whose color PNG is cut short."""
    if shared is not None:
        names = ["tabletop_00", "tabletop_04", "tabletop_07"]
        folder.mkdir()
        for n in names:
            (folder / n).symlink_to(shared / "frames" / n, target_is_directory=True)
    else:
        make_frames(folder, 3)
        names = ["f00", "f01", "f02"]
    broken = folder / "zz_broken"
    broken.mkdir()
    first = folder / names[0]
    (broken / "camera.json").write_text((first / "camera.json").read_text())
    (broken / "color.png").write_bytes((first / "color.png").read_bytes()[:200])
    (broken / "depth.png").write_bytes((first / "depth.png").read_bytes())
    return names


def test_ray_replay_writes_what_the_in_process_replay_writes(cluster, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from tests.conftest import SHARED_DATA

    shared = SHARED_DATA if (SHARED_DATA / "frames" / "tabletop_00").is_dir() else None
    frames = tmp_path / "frames"
    names = replay_input(frames, shared)
    args = [str(frames), "--no-views"] + ([] if shared else ["--classes", CLASSES])
    # in-process with two workers runs torch on one thread each, as the Ray workers do: on
    # real frames an object near a naming threshold can be named differently on two threads
    # (measured: tabletop_04's third object 'box' on two threads, 'unknown' on one)
    assert main(["replay", *args, "--out", str(tmp_path / "local"), "--workers", "2"]) == 1
    assert main(["replay", *args, "--out", str(tmp_path / "ray"), "--ray", cluster.address,
                 "--workers", "2"]) == 1  # fmt: skip
    local = {ln["frame_id"]: ln for ln in lines(tmp_path / "local")}
    remote = {ln["frame_id"]: ln for ln in lines(tmp_path / "ray")}
    assert sorted(remote) == sorted(local) == [*names, "zz_broken"]
    assert remote["zz_broken"]["status"] == local["zz_broken"]["status"] == "error"
    assert remote["zz_broken"]["error"] == local["zz_broken"]["error"]  # same, from a worker
    objects = 0
    for fid in names:
        a, b = remote[fid]["result"]["objects"], local[fid]["result"]["objects"]
        assert [o["label"] for o in a] == [o["label"] for o in b], fid
        objects += len(a)
        for oa, ob in zip(a, b, strict=True):
            ta = np.array(oa["pose"]["matrix"])[:3, 3]
            tb = np.array(ob["pose"]["matrix"])[:3, 3]
            assert np.linalg.norm(ta - tb) < 1e-3, fid  # 1 mm
        # the workers wrote the meshes the line names, into OUT
        assert len(remote[fid]["meshes"]) == len(a)
        for rel in remote[fid]["meshes"].values():
            assert (tmp_path / "ray" / rel).stat().st_size > 0
    assert objects >= 2 * len(names)
    summary = json.loads((tmp_path / "ray" / "summary.json").read_text())
    assert summary["complete"] and summary["ok"] == len(names) and summary["errors"] == 1
    assert summary["source"].startswith("ray ")


def test_ray_replay_interrupted_killed_and_rerun_records_every_frame_once(
    cluster, tmp_path
) -> None:  # type: ignore[no-untyped-def]
    """Ctrl-C lets the frame in flight finish and exits 130 with an incomplete summary; a hard
    kill after that loses at most the frames in flight; the rerun does the rest, once each."""
    frames = tmp_path / "frames"
    make_frames(frames, 6)
    out = tmp_path / "out"
    results = out / "results.jsonl"
    cmd = [EXE, "replay", str(frames), "--out", str(out), "--classes", CLASSES, "--no-views",
           "--ray", cluster.address, "--workers", "1"]  # fmt: skip

    def run_until(count: int, sig: int) -> int:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_until(
                lambda: results.is_file() and len(results.read_text().splitlines()) >= count,
                120,
                f"{count} frames recorded",
            )
            proc.send_signal(sig)
            return proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()

    assert run_until(1, signal.SIGINT) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["complete"]
    interrupted = [ln["frame_id"] for ln in lines(out)]
    run_until(len(interrupted) + 1, signal.SIGKILL)  # no clean-up at all
    first = [ln["frame_id"] for ln in lines(out)]
    assert len(interrupted) < len(first) < 6
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    ids = [ln["frame_id"] for ln in lines(out)]
    assert sorted(ids) == [f"f{i:02d}" for i in range(6)]  # every frame, exactly once
    assert ids[: len(first)] == first  # the earlier runs' lines kept as they were
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["this_run"]["skipped"] == len(first)


def test_serve_sigterm_removes_the_app(served) -> None:  # type: ignore[no-untyped-def]
    """Last in this module: it stops the fixture's server."""
    _, proc = served
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    wait_until(lambda: "warpgrasp" not in serve.status().applications, 30, "app removed")
