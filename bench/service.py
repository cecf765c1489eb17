"""Service benchmark: end-to-end POST /predict on the real 640x480 frames with every object
fitted and grasped (per-stage times), POST /v1/place on rendered 640x480 frames of the three
placement tasks, a soak with concurrent clients, and the server's resident memory as requests
accumulate. The in-run baseline is GET /healthz on the same server.

    python bench/service.py [--repeats 3] [--clients 4] [--soak-s 60]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import SHARED_DATA, machine, table, write_section
from tests.live_server import live_server


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def server_pid(port: int) -> int:
    import subprocess

    out = subprocess.run(
        ["pgrep", "-f", f"warpgrasp serve --host 127.0.0.1 --port {port}"],
        capture_output=True,
        text=True,
    )
    return int(out.stdout.split()[0])


def narrowest_width(obj: dict) -> float:
    """The object's narrowest horizontal extent, metres: its mesh in its own frame (z up)."""
    pose = np.asarray(obj["pose"]["matrix"])
    local = (np.asarray(obj["mesh"]["vertices"]) - pose[:3, 3]) @ pose[:3, :3]
    return float(np.ptp(local[:, :2], axis=0).min())


def machine_speed_ms(folder: Path) -> float:
    """The perception bench's machine-speed baseline: back-projecting the frame's depth (median
    of 20, ms), to say what state the machine was in. It is memory-bound and swings more than
    the request does (measured on one AMD EPYC: 3-20 ms, while tabletop_00's request took
    2.5-3.1 s), so it tells a slow phase from a fast one, not by how much."""
    from bench.perception import timed
    from warpgrasp.frames import RGBDFrame
    from warpgrasp.pipelines.clouds import backproject

    frame = RGBDFrame.load(folder)
    return 1000 * timed(lambda: backproject(frame.depth_m, frame.camera), repeats=20)


def payload(folder: Path) -> dict:
    return {
        "files": {
            "color": ("color.png", (folder / "color.png").read_bytes(), "image/png"),
            "depth": ("depth.png", (folder / "depth.png").read_bytes(), "image/png"),
        },
        "data": {"camera": (folder / "camera.json").read_text()},
    }


def place_frames(folder: Path) -> list[tuple[str, str, str, Path]]:
    """bench/placement.py's first rendered frame of each placement task (SYNTHETIC), saved
    under ``folder``: (task, child, parent, frame folder) each."""
    from bench.placement import rendered_frame
    from warpgrasp.models.zoo.place_demos import TASKS

    out = []
    for task, (child, parent) in TASKS.items():
        scene = rendered_frame(task, 0, 0)[-1]
        out.append((task, child, parent, scene.frame.save(folder / task)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--soak-s", type=float, default=60.0)
    args = ap.parse_args()
    frames = [SHARED_DATA / "frames" / n for n in ("tabletop_00", "tabletop_04", "tabletop_07")]
    frames = [f for f in frames if f.exists()]
    if not frames:
        sys.exit("needs ../shared/data/frames")
    with live_server({"WARPGRASP_WORKERS": "1", "WARPGRASP_QUEUE_SIZE": "2"}, timeout=120) as url:
        pid = server_pid(int(url.rsplit(":", 1)[1]))
        rss = [("after start", rss_mb(pid))]
        t0 = time.perf_counter()
        for _ in range(20):
            httpx.get(f"{url}/healthz")
        health_ms = (time.perf_counter() - t0) / 20 * 1000
        stroke_mm = 1000 * httpx.get(f"{url}/v1/models").json()["gripper"]["stroke_m"]
        speed_ms = [machine_speed_ms(frames[0])]  # while the server idles
        rows, requests = [], 0
        for folder in frames:
            lat, stages, objs, grasps = [], [], 0, 0
            for _ in range(args.repeats):
                t1 = time.perf_counter()
                r = httpx.post(f"{url}/predict", **payload(folder), timeout=300)
                lat.append(time.perf_counter() - t1)
                requests += 1
                res = r.json()
                stages.append(res["timings_ms"])
                objs = len(res["objects"])
                grasps = sum(1 for o in res["objects"] if o["grasps"])
                # why an object has none: its narrowest horizontal width (object frame, z up)
                # against the gripper's stroke
                ungrasped = [
                    f"{o['label']} {1000 * narrowest_width(o):.0f} mm"
                    for o in res["objects"]
                    if not o["grasps"]
                ]
            st = {k: np.median([s[k] for s in stages]) / 1000 for k in stages[0]}
            rows.append(
                [
                    folder.name,
                    objs,
                    grasps,
                    f"{np.median(lat):.2f}",
                    f"{st.get('perception_ms', 0):.2f}",
                    f"{st.get('shape_ms', 0):.2f}",
                    f"{st.get('grasp_ms', 0):.2f}",
                    ", ".join(ungrasped) or "-",
                ]
            )
            print(rows[-1], flush=True)
        place_rows = []
        with tempfile.TemporaryDirectory() as tmp:
            for task, child, parent, folder in place_frames(Path(tmp)):
                form = payload(folder)
                form["data"]["request"] = json.dumps({"child": child, "parent": parent})
                lat, stages, codes_place = [], [], []
                for _ in range(args.repeats):
                    t1 = time.perf_counter()
                    r = httpx.post(f"{url}/v1/place", **form, timeout=300)
                    lat.append(time.perf_counter() - t1)
                    requests += 1
                    codes_place.append(r.status_code)
                    if r.status_code == 200:
                        stages.append(r.json()["timings_ms"])
                st = {k: np.median([x[k] for x in stages]) for k in stages[0]} if stages else {}
                place_rows.append(
                    [
                        task,
                        ", ".join(str(c) for c in sorted(set(codes_place))),
                        f"{np.median(lat):.2f}",
                        f"{st.get('perception_ms', 0) / 1000:.2f}",
                        f"{st.get('shape_ms', 0) / 1000:.2f}",
                        f"{st.get('placement_ms', 0):.0f}",
                        f"{st.get('grasp_ms', 0):.0f}",
                    ]
                )
                print(place_rows[-1], flush=True)
        rss.append((f"after {requests} requests", rss_mb(pid)))
        speed_ms.append(machine_speed_ms(frames[0]))
        codes: dict[int, int] = {}
        lock = threading.Lock()
        stop = time.monotonic() + args.soak_s

        def client(i: int) -> None:
            nonlocal requests
            while time.monotonic() < stop:
                try:
                    code = httpx.post(
                        f"{url}/predict", **payload(frames[i % len(frames)]), timeout=300
                    ).status_code
                except httpx.HTTPError:
                    code = -1
                with lock:
                    codes[code] = codes.get(code, 0) + 1
                    requests += 1
                if code == 503:
                    time.sleep(0.5)

        t2 = time.perf_counter()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(args.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        soak_s = time.perf_counter() - t2
        rss.append((f"after {requests} requests (soak)", rss_mb(pid)))
    text = table(
        [
            "frame",
            "objects",
            "objects with grasps",
            "POST /predict s (median)",
            "perception s",
            "shape s",
            "grasps s",
            "without grasps (narrowest width)",
        ],
        rows,
    )
    place_text = table(
        [
            "task",
            "status",
            "POST /v1/place s (median)",
            "perception s",
            "shape s",
            "placement ms",
            "grasp ms",
        ],
        place_rows,
    )
    soak = (
        f"{args.clients} clients for {soak_s:.0f} s: status codes {json.dumps(codes)}; "
        f"{codes.get(200, 0) / soak_s:.2f} successful frames/s"
    )
    mem = ", ".join(f"{k}: {v:.0f} MiB" for k, v in rss)
    print(
        text,
        place_text,
        soak,
        mem,
        f"machine speed {speed_ms[0]:.1f} / {speed_ms[1]:.1f} ms",
        sep="\n",
    )
    write_section(
        "service",
        f"""## Service end to end (`bench/service.py`)

Machine: {machine()}.
A real `warpgrasp serve` (1 worker, queue 2) on 127.0.0.1, embedded default, the real frames
posted {args.repeats} times each; every object is named and fitted (or called unknown and given
its box) and offered grasps; the last column lists any without one, with its narrowest
horizontal width (the gripper opens {stroke_mm:.0f} mm). Baselines in the same
run: `GET /healthz` takes {health_ms:.1f} ms; the machine's speed, as the perception bench
reads it (back-projecting {frames[0].name}'s depth, the server idle), {speed_ms[0]:.1f} ms before
the requests and {speed_ms[1]:.1f} ms after them: memory-bound, it swings more than the
requests do, but tells a slow phase of the machine from a fast one. Targets: median at most
3 s per frame; no errors but 503s under 4 concurrent clients; resident memory under 2.5 GiB.

{text}

`POST /v1/place` on one rendered 640x480 frame (SYNTHETIC: our renderer and sensor model) of each
placement task, both objects upright on the table, {args.repeats} times each, the same server
(target: median at most 3 s). Placement ms: the transfer and refinement after the fits; grasp
ms: the pick grasp that leaves the placement possible, and the place poses.

{place_text}

Soak: {soak}. Resident memory: {mem}.
""",
    )


if __name__ == "__main__":
    main()
