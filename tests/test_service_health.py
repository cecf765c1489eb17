"""The service starts on the embedded default and answers its health and model endpoints."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from .live_server import free_port, live_server

pytestmark = pytest.mark.e2e


def test_health_ready_and_models_on_a_real_server() -> None:
    with live_server() as url:
        r = httpx.get(f"{url}/healthz")
        assert r.status_code == 200 and r.json() == {"status": "ok"}
        assert httpx.get(f"{url}/readyz").json() == {"status": "ready"}
        models = httpx.get(f"{url}/v1/models").json()
        assert {"mug", "cup", "bowl", "bottle", "box", "plate"} <= {
            m["name"] for m in models["shape_models"]
        }
        assert models["detector"] == "none" and models["device"] in ("cpu", "cuda")
        # every bundled category comes with its demonstrations, named
        demos = models["demonstrations"]
        assert {m["name"] for m in models["shape_models"]} <= set(demos)
        assert all(d and all(x["name"] and x["source"] for x in d) for d in demos.values())
        assert {"mug.rim", "mug.handle"} <= {x["name"] for x in demos["mug"]}
        spec = httpx.get(f"{url}/openapi.json").json()
        assert "/healthz" in spec["paths"]


def test_invalid_settings_stop_the_server_with_a_named_error() -> None:
    exe = Path(sys.executable).with_name("warpgrasp")
    out = subprocess.run(
        [str(exe), "serve", "--port", str(free_port())],
        env={"PATH": "/usr/bin:/bin", "WARPGRASP_SEGMENTER": "sam"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "sam_checkpoint" in out.stderr and "Traceback" not in out.stderr


def test_the_pipeline_is_warmed_up_before_the_service_says_ready(caplog) -> None:
    """Start-up runs one rendered frame through the pipeline on the worker that will serve,
    so the first robot request does not pay first-call costs; a failing warm-up is logged and
    the service still comes up."""
    import json
    import logging

    from warpgrasp.service.app import ServiceState
    from warpgrasp.settings import Settings

    state = ServiceState(Settings())
    pool = state.start_pool()
    try:
        with caplog.at_level(logging.INFO, logger="warpgrasp.service"):
            pool.submit(state.load).result()
            assert state.ready
            events = [json.loads(r.getMessage()) for r in caplog.records]
            assert [e["event"] for e in events] == ["warm-up"] and events[0]["seconds"] > 0

            def broken(*args, **kwargs):
                raise RuntimeError("no frame today")

            state.pipeline.predict = broken
            pool.submit(state.warm_up).result()
            failed = json.loads(caplog.records[-1].getMessage())
            assert failed["event"] == "warm-up failed" and "no frame today" in failed["error"]
    finally:
        pool.shutdown(wait=True)


def test_uploads_are_decoded_off_the_event_loop(monkeypatch) -> None:
    """Decoding an upload takes 15-20 ms at 640x480 and far longer at the pixel limit: on the
    event loop it would hold up /healthz and every other request. A real server, in this
    process so that the decoder can be watched."""
    import json
    import threading

    import uvicorn

    from warpgrasp.frames import encode_png
    from warpgrasp.service import app as service_app
    from warpgrasp.settings import Settings
    from warpgrasp.synthetic import tabletop_scene

    decoded_on: list[int] = []
    real = service_app.decode_color

    def watched(data: bytes):
        decoded_on.append(threading.get_ident())
        return real(data)

    monkeypatch.setattr(service_app, "decode_color", watched)
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            service_app.create_app(Settings()), host="127.0.0.1", port=port, log_level="warning"
        )
    )
    loop_thread = threading.Thread(target=server.run)
    loop_thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        frame = tabletop_scene(["mug"], seed=2).frame
        r = httpx.post(
            f"{url}/predict",
            files={
                "color": ("c.png", encode_png(frame.color), "image/png"),
                "depth": ("d.png", encode_png(frame.depth), "image/png"),
            },
            data={
                "camera": json.dumps(frame.camera.to_json()),
                "options": json.dumps({"include_mesh": False}),
            },
            timeout=120,
        )
        assert r.status_code == 200, r.text
    finally:
        server.should_exit = True
        loop_thread.join(timeout=60)
    assert decoded_on and loop_thread.ident not in decoded_on
