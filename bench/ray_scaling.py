"""Scale-out on Ray, against the plain service in the same run: POST /predict throughput and
median latency with one and two one-core Serve replicas, the plain ``warpgrasp serve`` on one
thread (the per-request overhead of Serve is the difference) and on every core (what a user
has without Ray); then replay frames/s in-process and on Ray actors against ``--workers``.

Frames: RENDERED (the project's synthetic tabletop scenes, three objects each) and REAL (the
annotated D435 frames of ../shared/data/frames, when present); each table says which.

    python bench/ray_scaling.py [--repeats 3] [--requests 16]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import SHARED_DATA, machine, table, write_section
from tests.live_server import free_port
from warpgrasp.frames import RGBDFrame, encode_png
from warpgrasp.synthetic import tabletop_scene

EXE = str(Path(sys.executable).with_name("warpgrasp"))
REAL = ("tabletop_00", "tabletop_04", "tabletop_07")


def frames() -> dict[str, list[RGBDFrame]]:
    rendered = []
    for i in range(3):
        scene = tabletop_scene(["mug", "bowl", "box"], seed=200 + i, distance=0.75)
        rendered.append(
            RGBDFrame(scene.frame.color, scene.frame.depth, scene.frame.camera, f"rendered_{i}")
        )
    folders = [SHARED_DATA / "frames" / n for n in REAL]
    return {"rendered": rendered, "real": [RGBDFrame.load(p) for p in folders if p.exists()]}


def form(frame: RGBDFrame) -> dict:
    return {
        "files": {
            "color": ("c.png", encode_png(frame.color), "image/png"),
            "depth": ("d.png", encode_png(frame.depth), "image/png"),
        },
        "data": {"camera": json.dumps(frame.camera.to_json())},
    }


@contextmanager
def server(cmd: list[str], env: dict[str, str], timeout: float = 180) -> Iterator[str]:
    port = free_port()
    proc = subprocess.Popen(
        [*cmd, "--port", str(port)],
        env={**os.environ, **env},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"{cmd} exited with {proc.returncode}")
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{cmd} not ready within {timeout} s")
            time.sleep(0.3)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()


def closed_loop(url: str, forms: list[dict], requests: int, clients: int) -> tuple[float, int]:
    """frames/s of ``clients`` clients sending ``requests`` frames in all, each its next as soon
    as its last is answered (a 503 waits its Retry-After and is sent again); and the 503s."""
    left, refused = [requests], [0]
    lock = threading.Lock()

    def client(i: int) -> None:
        k = i
        while True:
            with lock:
                if left[0] <= 0:
                    return
                left[0] -= 1
            while True:
                r = httpx.post(f"{url}/predict", **forms[k % len(forms)], timeout=300)
                if r.status_code != 503:
                    break
                with lock:
                    refused[0] += 1
                time.sleep(float(r.headers.get("retry-after", 1)))
            assert r.status_code == 200, r.text
            k += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return requests / (time.perf_counter() - t0), refused[0]


def measure(
    url: str, sets: dict[str, list[RGBDFrame]], repeats: int, requests: int, clients: int
) -> dict[str, dict[str, float]]:
    """Per frame set: median latency of one client alone, then frames/s of ``clients``
    closed-loop clients sending ``requests`` frames in all (a 503 waits its Retry-After)."""
    out: dict[str, dict[str, float]] = {}
    with httpx.Client(timeout=10) as http:  # one connection: the server's time, not TLS setup
        http.get(f"{url}/healthz")
        t0 = time.perf_counter()
        for _ in range(20):
            http.get(f"{url}/healthz")
        health_ms = (time.perf_counter() - t0) / 20 * 1000
    for name, fs in sets.items():
        if not fs:
            continue
        forms = [form(f) for f in fs]
        httpx.post(f"{url}/predict", **forms[0], timeout=300)  # first call of this set
        lat, outside = [], []
        for _ in range(repeats):
            for fm in forms:
                t1 = time.perf_counter()
                r = httpx.post(f"{url}/predict", **fm, timeout=300)
                lat.append(time.perf_counter() - t1)
                assert r.status_code == 200, r.text
                # what the request cost beyond the pipeline itself (upload, decoding, the
                # answer's JSON, and under Ray the proxy and the router): the pipeline's own
                # time varies 1.1-1.6 s from frame to frame, this part far less
                outside.append(lat[-1] - r.json()["timings_ms"]["total_ms"] / 1000)
        fps, refused = closed_loop(url, forms, requests, clients)
        out[name] = {
            "latency_s": float(np.median(lat)),
            "outside_ms": 1000 * float(np.median(outside)),
            "frames_per_s": fps,
            "refused": refused,
            "healthz_ms": health_ms,
        }
        print(name, out[name], flush=True)
    return out


def replay_rate(frames_dir: Path, extra: list[str]) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench-replay-"))
    subprocess.run(
        [
            EXE,
            "replay",
            str(frames_dir),
            "--out",
            str(out),
            "--no-views",
            "--meshes",
            "none",
            *extra,
        ],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=1200,
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] == summary["frames"], summary["failures"]
    return float(summary["this_run"]["frames_per_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--requests", type=int, default=16)
    ap.add_argument("--replay-frames", type=int, default=8)
    args = ap.parse_args()
    sets = frames()
    env = {"WARPGRASP_DEMONSTRATIONS_DIR": tempfile.mkdtemp(prefix="bench-demos-")}
    configs = [
        ("plain serve, 1 thread", [EXE, "serve"], {"OMP_NUM_THREADS": "1"}, 2),
        ("plain serve, all cores", [EXE, "serve"], {}, 2),
        ("Ray Serve, 1 replica x 1 CPU", [EXE, "serve", "--ray", "--replicas", "1"], {}, 2),
        ("Ray Serve, 2 replicas x 1 CPU", [EXE, "serve", "--ray", "--replicas", "2"], {}, 4),
    ]
    results = {}
    for label, cmd, extra_env, clients in configs:
        print("==", label, flush=True)
        with server(cmd, {**env, **extra_env}) as url:
            results[label] = measure(url, sets, args.repeats, args.requests, clients)

    rows = []
    one = results["Ray Serve, 1 replica x 1 CPU"]
    plain1 = results["plain serve, 1 thread"]
    for label, res in results.items():
        for name, m in res.items():
            rows.append(
                [
                    label,
                    name.upper(),
                    f"{m['latency_s']:.2f}",
                    f"{m['frames_per_s']:.2f}",
                    f"{m['frames_per_s'] / one[name]['frames_per_s']:.2f}x",
                    m["refused"],
                    f"{m['outside_ms']:.0f}",
                    f"{m['healthz_ms']:.1f}",
                ]
            )
    overhead = [
        f"{name.upper()}: {one[name]['outside_ms'] - plain1[name]['outside_ms']:+.0f} ms a "
        f"request, {(one[name]['outside_ms'] - plain1[name]['outside_ms']) / (10 * one[name]['latency_s']):+.1f}% "
        f"of its {one[name]['latency_s']:.2f} s"
        for name in one
    ]

    frames_dir = Path(tempfile.mkdtemp(prefix="bench-frames-"))
    for i in range(args.replay_frames):
        scene = tabletop_scene(["mug", "bowl", "box"], seed=300 + i, distance=0.75)
        scene.frame.save(frames_dir / f"f{i:02d}")
    replay_rows = []
    for label, extra in [
        ("in-process, --workers 1 (all cores)", []),
        ("in-process, --workers 2 (1 thread each)", ["--workers", "2"]),
        ("--ray, --workers 1 (1 CPU)", ["--ray", "--workers", "1"]),
        ("--ray, --workers 2 (1 CPU each)", ["--ray", "--workers", "2"]),
    ]:
        rate = replay_rate(frames_dir, extra)
        replay_rows.append([label, f"{rate:.2f}"])
        print(label, rate, flush=True)

    text = table(
        [
            "server",
            "frames",
            "POST /predict s (median, alone)",
            "frames/s (closed loop)",
            "vs 1 replica",
            "503s retried",
            "ms outside the pipeline",
            "GET /healthz ms",
        ],
        rows,
    )
    body = (
        "## Scale-out on Ray (`bench/ray_scaling.py`)\n\n"
        f"{machine()}; Ray {__import__('ray').__version__}, a local cluster of this machine's "
        "cores. RENDERED: the project's synthetic tabletop scenes (mug, bowl, box); REAL: "
        f"{', '.join(REAL)} of ../shared/data/frames. Latency: one client alone, "
        f"{args.repeats} passes over the frames; throughput: {args.requests} frames from "
        "2 clients (4 with two replicas) in a closed loop.\n\n"
        f"{text}\n\n"
        "Serve's per-request overhead: the time a request takes beyond the pipeline's own "
        "(`timings_ms.total_ms`), 1 replica of 1 CPU against the plain service on one thread, "
        f"same frames: {'; '.join(overhead)}.\n\n"
        f"Replay of {args.replay_frames} RENDERED frames (meshes and views off; frames/s of "
        "the run itself, after the workers loaded):\n\n"
        + table(["replay", "frames/s"], replay_rows)
    )
    write_section("ray-scaling", body)
    print(body)


if __name__ == "__main__":
    main()
