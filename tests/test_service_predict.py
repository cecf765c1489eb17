"""POST /predict on a real server (uvicorn on 127.0.0.1) through the real SDK: a round trip,
every bad-input class, auth, graceful shut-down, and fuzzing of the multipart fields. End-to-end
tier; busy, deadline and loading branches are in test_service_fast.py on a gated stub."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warpgrasp.clients import AsyncClient, Client, WarpgraspError
from warpgrasp.frames import encode_png
from warpgrasp.synthetic import tabletop_scene

from .live_server import live_server
from .stubs import stub_uvicorn

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def scene():
    return tabletop_scene(["mug", "box", "bowl"], seed=11, distance=0.8)


@pytest.fixture(scope="module")
def server():
    with live_server({"WARPGRASP_MAX_UPLOAD_MB": "4", "WARPGRASP_QUEUE_SIZE": "1"}) as url:
        yield url


def form(scene, **override):
    f = scene.frame
    files = {
        "color": ("c.png", encode_png(f.color), "image/png"),
        "depth": ("d.png", encode_png(f.depth), "image/png"),
    }
    data = {"camera": json.dumps(f.camera.to_json())}
    for k, v in override.items():
        (files if k in ("color", "depth") else data)[k] = v
    return {"files": files, "data": data}


def test_round_trip_through_the_sdk(server, scene) -> None:
    with Client(server) as client:
        res = client.predict(scene.frame, include_mask=True)
    assert res.frame_id and res.timings_ms["total_ms"] > 0
    assert len(res.objects) == 3
    # naming by fitting: each object gets a bundled category, and most get the right one (a
    # mug whose handle is out of view is a fair "cup"; naming accuracy is reported in the notes)
    truth = {k: cat for k, cat in enumerate(["mug", "box", "bowl"])}
    right = 0
    for obj in res.objects:
        mask = obj.mask.decode() if obj.mask else None
        assert mask is not None
        k = int(np.argmax([(mask & (scene.masks == j)).sum() for j in truth]))
        right += obj.label == truth[k]
        assert obj.label in {"mug", "cup", "bowl", "box", "can", "bottle", "plate", "unknown"}
    assert right >= 2
    for obj in res.objects:
        m = obj.pose.as_array()
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-6)
        assert obj.pose_world is not None  # the synthetic camera carries extrinsics
        mesh = obj.mesh_trimesh()
        assert len(mesh.vertices) > 100 and len(mesh.faces) > 100
        assert obj.mask is not None and obj.mask.decode().sum() > 200
    # the world pose puts each object on the table (z of its origin above 0, below 30 cm)
    for obj in res.objects:
        z = obj.pose_world.position[2]
        assert 0.0 < z < 0.3


def test_glb_meshes_and_no_meshes(server, scene) -> None:
    with Client(server) as client:
        glb = client.predict(scene.frame, mesh_format="glb", max_objects=1)
        none = client.predict(scene.frame, include_mesh=False, max_objects=1)
    assert glb.objects[0].mesh is not None and glb.objects[0].mesh.glb_base64
    assert len(glb.objects[0].mesh_trimesh().vertices) > 100
    assert none.objects[0].mesh is None


def test_async_client(server, scene) -> None:
    import asyncio

    async def go():
        async with AsyncClient(server) as client:
            return await client.predict(
                scene.frame.color, scene.frame.depth, scene.frame.camera, max_objects=1
            )

    assert len(asyncio.run(go()).objects) == 1


def _png_bytes(arr) -> bytes:
    return encode_png(arr)


BAD = [
    (
        "8-bit depth",
        lambda s: {
            "depth": ("d.png", _png_bytes((s.frame.depth // 256).astype(np.uint8)), "image/png")
        },
        "depth",
    ),
    (
        "truncated color",
        lambda s: {"color": ("c.png", encode_png(s.frame.color)[:500], "image/png")},
        "color",
    ),
    ("empty color", lambda s: {"color": ("c.png", b"", "image/png")}, "color"),
    (  # a few kilobytes that would decode to 60 MB: refused by its header, before decoding
        "huge color",
        lambda s: {
            "color": ("c.png", _png_bytes(np.zeros((4000, 5000, 3), np.uint8)), "image/png")
        },
        "color",
    ),
    (
        "mismatched sizes",
        lambda s: {"depth": ("d.png", _png_bytes(s.frame.depth[:100]), "image/png")},
        "depth",
    ),
    ("bad camera JSON", lambda s: {"camera": "{not json"}, "camera"),
    (
        "absurd intrinsics",
        lambda s: {"camera": json.dumps({**s.frame.camera.to_json(), "fx": -3})},
        "camera",
    ),
    (
        "camera size mismatch",
        lambda s: {"camera": json.dumps({**s.frame.camera.to_json(), "width": 320})},
        "camera",
    ),
    ("bad options JSON", lambda s: {"options": "{"}, "options"),
    ("unknown option", lambda s: {"options": json.dumps({"max_object": 2})}, "options"),
    ("wrong option type", lambda s: {"options": json.dumps({"max_objects": "many"})}, "options"),
]


@pytest.mark.parametrize(("name", "change", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_gets_a_named_4xx_and_the_server_keeps_serving(
    server, scene, name, change, field
) -> None:
    r = httpx.post(f"{server}/predict", **form(scene, **change(scene)), timeout=60)
    assert r.status_code == 422, (name, r.status_code, r.text)
    body = r.json()
    assert body["field"] == field and body["detail"].startswith(field)
    assert httpx.get(f"{server}/healthz").status_code == 200


def test_missing_field_and_too_large(server, scene) -> None:
    f = form(scene)
    del f["files"]["depth"]
    r = httpx.post(f"{server}/predict", **f, timeout=30)
    assert r.status_code == 422 and r.json()["field"] == "depth"
    big = np.random.default_rng(0).integers(
        0, 255, (1500, 1500, 3), dtype=np.uint8
    )  # ~6.7 MB PNG > 4 MB
    r = httpx.post(
        f"{server}/predict",
        **form(scene, color=("c.png", encode_png(big), "image/png")),
        timeout=30,
    )
    assert r.status_code == 413 and "limit" in r.json()["detail"]


def test_sdk_raises_with_status_and_field(server, scene) -> None:
    with Client(server) as client, pytest.raises(WarpgraspError) as info:
        client.predict(scene.frame.color, scene.frame.depth[:, :100], scene.frame.camera)
    assert info.value.status == 422 and info.value.field == "depth"
    assert info.value.request_id


def test_sdk_reports_an_unreachable_server_after_bounded_retries() -> None:
    from .live_server import free_port

    with (
        Client(f"http://127.0.0.1:{free_port()}", max_retries=2, backoff_s=0.01) as client,
        pytest.raises(WarpgraspError, match="cannot reach"),
    ):
        client.models()


def test_sdk_timeout_is_a_clear_error_and_the_frame_is_not_sent_again() -> None:
    """A read timeout over a real socket is not retried (the server is still working on the
    frame; sending it again would queue it twice) and surfaces as a WarpgraspError that says
    what happened. The frame is held in the worker by a gate, not by being slow."""
    with stub_uvicorn() as (url, stub):
        stub.gate = threading.Event()
        with (
            Client(url, timeout=0.3, max_retries=3, backoff_s=0.01) as client,
            pytest.raises(WarpgraspError, match=r"within the 0\.3 s timeout \(ReadTimeout") as info,
        ):
            client.predict(tabletop_scene(["mug"], seed=1).frame)
        assert info.value.status is None
        stub.gate.set()
        assert len(stub.frames) == 1  # sent once


def test_sdk_camera_argument_is_json_text_a_mapping_or_a_file(server, scene, tmp_path) -> None:
    cam = scene.frame.camera.to_json()
    with Client(server) as client:
        with pytest.raises(FileNotFoundError, match="neither camera JSON text nor a file"):
            client.predict(scene.frame.color, scene.frame.depth, str(tmp_path / "missing.json"))
        path = tmp_path / "camera.json"
        path.write_text(json.dumps(cam))
        for camera in (cam, json.dumps(cam), path, str(path)):
            res = client.predict(
                scene.frame.color, scene.frame.depth, camera, max_objects=1, include_mesh=False
            )
            assert len(res.objects) == 1


def test_request_id_is_returned_and_metrics_count(server) -> None:
    r = httpx.get(f"{server}/v1/models", headers={"X-Request-ID": "abc123"})
    assert r.headers["x-request-id"] == "abc123"
    for junk in ("x" * 500, "a b", '{"json": 1}'):  # not a plain token: a fresh id instead
        got = httpx.get(f"{server}/healthz", headers={"X-Request-ID": junk}).headers
        assert got["x-request-id"] != junk and len(got["x-request-id"]) == 16
    assert httpx.get(f"{server}/healthz").headers["x-request-id"]  # one is always given
    text = httpx.get(f"{server}/metrics").text
    assert 'warpgrasp_requests_total{code="200",route="/v1/models"}' in text
    # the stage histogram is declared from the start (its samples come with the first frame)
    assert "# TYPE warpgrasp_stage_seconds histogram" in text and "warpgrasp_in_flight" in text


def test_auth_on() -> None:
    with live_server({"WARPGRASP_API_KEY": "s3cret"}) as url:
        assert httpx.get(f"{url}/healthz").status_code == 200
        assert httpx.get(f"{url}/v1/models").status_code == 401
        assert (
            httpx.get(f"{url}/v1/models", headers={"Authorization": "Bearer wrong"}).status_code
            == 401
        )
        assert (
            httpx.get(f"{url}/v1/models", headers={"Authorization": "Bearer s3cret"}).status_code
            == 200
        )
        with Client(url, api_key="s3cret") as c:
            assert "shape_models" in c.models()
        with Client(url, api_key="nope") as c, pytest.raises(WarpgraspError) as info:
            c.models()
        assert info.value.status == 401


def _in_flight(url: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    return float(
        next(x for x in text.splitlines() if x.startswith("warpgrasp_in_flight ")).split()[1]
    )


def test_sigterm_lets_the_request_in_flight_finish_then_exits_cleanly(scene) -> None:
    """Graceful shutdown: a frame being processed when the server is told to stop still gets
    its whole answer; the server then exits by that signal (uvicorn re-raises it once it has
    shut down, so a supervisor sees why it stopped) and takes no new connections."""
    import signal

    with live_server({"WARPGRASP_WORKERS": "1"}) as url:
        answers: list[httpx.Response] = []
        worker = threading.Thread(
            target=lambda: answers.append(httpx.post(f"{url}/predict", **form(scene), timeout=120))
        )
        worker.start()
        until = time.monotonic() + 30
        while _in_flight(url) < 1:  # the frame is in the worker
            assert time.monotonic() < until
            time.sleep(0.02)
        url.process.send_signal(signal.SIGTERM)
        worker.join(timeout=120)
        assert len(answers) == 1 and answers[0].status_code == 200, answers
        assert len(answers[0].json()["objects"]) == 3
        assert url.process.wait(timeout=60) == -signal.SIGTERM
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{url}/healthz", timeout=2)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    color=st.binary(max_size=200),
    depth=st.binary(max_size=200),
    camera=st.text(max_size=80),
    options=st.one_of(st.none(), st.text(max_size=40)),
)
def test_fuzzed_multipart_never_gets_a_500(server, color, depth, camera, options) -> None:
    data = {"camera": camera}
    if options is not None:
        data["options"] = options
    r = httpx.post(
        f"{server}/predict",
        files={"color": ("c", color), "depth": ("d", depth)},
        data=data,
        timeout=30,
    )
    assert 400 <= r.status_code < 500, r.text


def test_scores_say_how_well_the_named_model_explains_the_object(server, scene) -> None:
    with Client(server) as client:
        res = client.predict(scene.frame)
    for obj in res.objects:
        assert 0.0 <= obj.score <= 1.0
        if obj.label != "unknown":  # named by fitting: the score follows the fit's distance
            expected = np.exp(-obj.fit.observed_chamfer_mm / 3.0)
            assert abs(obj.score - expected) < 1e-6
            assert obj.score > 0.3  # named only when the model explains the points well
