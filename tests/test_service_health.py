"""The service starts on the embedded default and answers its health and model endpoints."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx

from .live_server import free_port, live_server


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
