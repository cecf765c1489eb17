"""Fakes at the seams for the fast tier: a pipeline that answers at once (or when a test lets
it), and the app around it in this process through Starlette's TestClient (an httpx client on
an ASGI transport; its ``with`` block runs the app's start-up and shut-down)."""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from starlette.testclient import TestClient

from warpgrasp.frames import RGBDFrame
from warpgrasp.models.grasping.gripper import load_gripper
from warpgrasp.results import PlaceRequest, PredictOptions, PredictResult
from warpgrasp.service.app import create_app
from warpgrasp.settings import Settings


@dataclass
class StubGrasps:
    demos: dict[str, list[Any]] = field(default_factory=dict)
    gripper: Any = field(default_factory=lambda: load_gripper("robotiq_2f85"))


class StubPipeline:
    """Answers every frame with no objects. ``gate``: when set by a test, each predict after
    start-up waits for it (a frame "in the worker" for exactly as long as the test wants);
    ``entered`` is set once a predict is waiting there; ``fail`` makes predict raise."""

    def __init__(self) -> None:
        self.grasps = StubGrasps()
        self.frames: list[RGBDFrame] = []
        self.gate: threading.Event | None = None
        self.entered = threading.Event()
        self.fail: Exception | None = None
        self.user_demos: list[Any] = []
        self.user_placements: list[Any] = []
        self.place_requests: list[PlaceRequest] = []

    def predict(self, frame: RGBDFrame, options: PredictOptions | None = None) -> PredictResult:
        self.frames.append(frame)
        if self.gate is not None:
            self.entered.set()
            assert self.gate.wait(30), "the test never opened the gate"
        if self.fail is not None:
            raise self.fail
        return PredictResult(frame_id="stub", timings_ms={"total_ms": 1.0}, objects=[])

    def set_user_demonstrations(self, demos: list[Any]) -> None:
        self.user_demos = list(demos)

    def set_user_placements(self, demos: list[Any]) -> None:
        self.user_placements = list(demos)

    def all_placements(self) -> list[Any]:
        """The real bundled placement demonstrations, then the user's."""
        from warpgrasp.pipelines.placement import bundled_placements

        return bundled_placements() + self.user_placements

    def place(self, frame: RGBDFrame, request: PlaceRequest) -> Any:
        """No objects in a stub frame: the child is never there (as the real stage says it)."""
        from warpgrasp.pipelines.placement import PlacementError

        self.frames.append(frame)
        self.place_requests.append(request)
        if self.fail is not None:
            raise self.fail
        raise PlacementError("child", f"no {request.child} in the frame (seen: nothing)")


def stub_app(stub: StubPipeline, settings: dict[str, Any]) -> Any:
    """The real app whose start-up loads ``stub`` (demonstrations in a fresh temporary folder
    unless the settings name one)."""
    settings.setdefault("demonstrations_dir", tempfile.mkdtemp(prefix="warpgrasp-demos-"))
    return create_app(Settings(**settings), build=lambda s, device: ({}, stub))


@contextmanager
def stub_service(
    pipeline: StubPipeline | None = None, raise_server_exceptions: bool = False, **settings: Any
) -> Iterator[tuple[TestClient, StubPipeline]]:
    """The real app on a stub pipeline, started (ready) and stopped around the block. Server
    errors come back as 500 responses, as a client would see them."""
    stub = pipeline or StubPipeline()
    app = stub_app(stub, settings)
    with TestClient(app, raise_server_exceptions=raise_server_exceptions) as client:
        stub.frames.clear()  # the warm-up frame
        try:
            yield client, stub
        finally:  # a failed test must not leave a worker waiting (shut-down waits for it)
            if stub.gate is not None:
                stub.gate.set()


@contextmanager
def stub_uvicorn(
    pipeline: StubPipeline | None = None, **settings: Any
) -> Iterator[tuple[str, StubPipeline]]:
    """The real app on a stub pipeline behind a real uvicorn on 127.0.0.1 (a thread of this
    process, so a test can gate the stub): for what only a real socket shows, such as a
    client's read timeout."""
    import time

    import httpx
    import uvicorn

    from .live_server import free_port

    stub = pipeline or StubPipeline()
    port = free_port()
    app = stub_app(stub, settings)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while not server.started or httpx.get(f"{url}/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the stub server did not start"
            time.sleep(0.02)
        stub.frames.clear()  # the warm-up frame
        yield url, stub
    finally:
        if stub.gate is not None:
            stub.gate.set()
        server.should_exit = True
        thread.join(timeout=30)
