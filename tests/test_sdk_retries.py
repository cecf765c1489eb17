"""The SDK's retry policy against scripted transports (httpx.MockTransport), sync and async:
what is sent again, how often, after how long, and what is raised. Fast tier: no server."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from warpgrasp.clients import AsyncClient, Client, WarpgraspError
from warpgrasp.frames import CameraIntrinsics

CAMERA = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0, 0.001)
COLOR = np.zeros((6, 8, 3), np.uint8)
DEPTH = np.full((6, 8), 500, np.uint16)
EMPTY = {"frame_id": "f", "timings_ms": {}, "objects": []}


class Script:
    """Answers requests from a list: an exception to raise, or (status, headers, json)."""

    def __init__(self, *steps):
        self.steps = list(steps)
        self.calls: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.calls.append(request)
        step = self.steps.pop(0)
        if isinstance(step, Exception):
            raise step
        status, headers, body = step
        return httpx.Response(status, headers=headers, json=body)


def sync_client(script: Script, **kw) -> Client:
    kw.setdefault("backoff_s", 0.0)
    return Client("http://robot", transport=httpx.MockTransport(script), **kw)


def run_async(script: Script, call, **kw):
    kw.setdefault("backoff_s", 0.0)

    async def go():
        async with AsyncClient("http://robot", transport=httpx.MockTransport(script), **kw) as c:
            return await call(c)

    return asyncio.run(go())


def dropped() -> httpx.RemoteProtocolError:
    return httpx.RemoteProtocolError("Server disconnected without sending a response.")


@pytest.mark.parametrize("flavour", ["sync", "async"])
def test_a_frame_whose_connection_dropped_mid_request_is_not_sent_again(flavour) -> None:
    """The server may have the frame already: a second copy would be processed twice."""
    script = Script(dropped(), (200, {}, EMPTY))
    with pytest.raises(WarpgraspError, match="failed mid-request") as info:
        if flavour == "sync":
            with sync_client(script, max_retries=3) as c:
                c.predict(COLOR, DEPTH, CAMERA)
        else:
            run_async(script, lambda c: c.predict(COLOR, DEPTH, CAMERA), max_retries=3)
    assert len(script.calls) == 1 and info.value.status is None


@pytest.mark.parametrize("flavour", ["sync", "async"])
def test_a_read_is_sent_again_after_a_dropped_connection(flavour) -> None:
    script = Script(dropped(), dropped(), (200, {}, {"shape_models": []}))
    if flavour == "sync":
        with sync_client(script, max_retries=3) as c:
            got = c.models()
    else:
        got = run_async(script, lambda c: c.models(), max_retries=3)
    assert got == {"shape_models": []} and len(script.calls) == 3


@pytest.mark.parametrize("flavour", ["sync", "async"])
def test_a_refused_connection_is_retried_then_named(flavour) -> None:
    """Refused: the request never reached a server, so even a frame may be sent again."""
    refused = [httpx.ConnectError("connection refused") for _ in range(3)]
    script = Script(*refused)
    with pytest.raises(WarpgraspError, match="cannot reach http://robot"):
        if flavour == "sync":
            with sync_client(script, max_retries=2) as c:
                c.predict(COLOR, DEPTH, CAMERA)
        else:
            run_async(script, lambda c: c.predict(COLOR, DEPTH, CAMERA), max_retries=2)
    assert len(script.calls) == 3  # the first try and two retries
    ok = Script(httpx.ConnectError("refused"), (200, {}, EMPTY))
    with sync_client(ok, max_retries=2) as c:
        assert c.predict(COLOR, DEPTH, CAMERA).frame_id == "f"
    assert len(ok.calls) == 2


def test_a_read_timeout_is_not_retried() -> None:
    script = Script(httpx.ReadTimeout("slow"), (200, {}, EMPTY))
    with (
        sync_client(script, max_retries=3, timeout=0.5) as c,
        pytest.raises(WarpgraspError, match=r"within the 0\.5 s timeout \(ReadTimeout"),
    ):
        c.predict(COLOR, DEPTH, CAMERA)
    assert len(script.calls) == 1


def test_503_is_retried_after_retry_after_capped_and_4xx_is_not(monkeypatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("warpgrasp.clients.sdk.time.sleep", slept.append)
    script = Script(
        (503, {"Retry-After": "2"}, {"detail": "busy"}),
        (503, {"Retry-After": "120"}, {"detail": "busy"}),
        (200, {}, EMPTY),
    )
    with sync_client(script, max_retries=3, max_backoff_s=5.0) as c:
        assert c.predict(COLOR, DEPTH, CAMERA).frame_id == "f"
    assert slept == [2.0, 5.0]  # the server's wait, capped at max_backoff_s
    refused = Script((422, {"x-request-id": "r1"}, {"detail": "depth: bad", "field": "depth"}))
    with sync_client(refused, max_retries=3) as c, pytest.raises(WarpgraspError) as info:
        c.predict(COLOR, DEPTH, CAMERA)
    assert len(refused.calls) == 1
    assert (info.value.status, info.value.field, info.value.request_id) == (422, "depth", "r1")


def test_retries_are_bounded_and_back_off_exponentially(monkeypatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("warpgrasp.clients.sdk.time.sleep", slept.append)
    script = Script(*[(503, {}, {"detail": "busy"}) for _ in range(4)])
    with (
        sync_client(script, max_retries=3, backoff_s=0.1) as c,
        pytest.raises(WarpgraspError, match="busy") as info,
    ):
        c.models()
    assert info.value.status == 503 and len(script.calls) == 4
    # 0.1 * 2^k, with up to 25% jitter
    for k, s in enumerate(slept):
        assert 0.1 * 2**k <= s <= 0.1 * 2**k * 1.25


def test_add_demonstration_takes_every_pose_form_and_refuses_a_bad_one_before_sending() -> None:
    import json

    from warpgrasp.frames import FrameError
    from warpgrasp.results import Pose

    m = np.eye(4)
    m[:3, 3] = [0.1, -0.2, 0.5]
    pose = Pose.from_matrix(m)
    forms = [m, m.tolist(), pose, pose.model_dump(), {"matrix": m.tolist()}]
    forms.append({"position": pose.position, "quaternion_xyzw": pose.quaternion_xyzw})
    for given in forms:
        script = Script((201, {}, {"name": "d"}))
        with sync_client(script) as c:
            got = c.add_demonstration(
                COLOR, DEPTH, CAMERA, category="mug", gripper_pose=given, name="d", box=[1, 2, 5, 6]
            )
        assert got == {"name": "d"}
        (sent,) = script.calls
        body = sent.read().decode("latin-1")
        sent_pose = json.loads(
            body.split('name="gripper_pose"')[1].split("\r\n\r\n")[1].split("\r\n")[0]
        )
        np.testing.assert_allclose(sent_pose, m, atol=1e-12)
        assert 'name="box"' in body and "[1.0, 2.0, 5.0, 6.0]" in body
    for bad in ({}, "[[1]]", np.eye(3), {"matrix": np.eye(4).tolist(), "colour": 1}):
        script = Script()
        with sync_client(script) as c, pytest.raises(FrameError) as info:
            c.add_demonstration(COLOR, DEPTH, CAMERA, category="mug", gripper_pose=bad, name="d")
        assert info.value.field.startswith("gripper_pose") and script.calls == []


def test_listing_and_deleting_demonstrations_quote_the_name() -> None:
    script = Script((200, {}, {"demonstrations": [{"name": "a b/c"}]}), (200, {}, {}))
    with sync_client(script) as c:
        assert c.demonstrations() == [{"name": "a b/c"}]
        c.delete_demonstration("a b/c")
    assert script.calls[1].method == "DELETE"
    assert script.calls[1].url.raw_path == b"/v1/demonstrations/a%20b%2Fc"
    gone = Script((404, {}, {"detail": "no demonstration named 'x'", "field": "name"}))
    with pytest.raises(WarpgraspError) as info:
        run_async(gone, lambda c: c.delete_demonstration("x"))
    assert info.value.status == 404 and info.value.field == "name"
