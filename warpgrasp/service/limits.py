"""Admission control: a bounded number of requests in the worker pool plus a bounded queue;
beyond that the service answers 503 with Retry-After instead of piling up work."""

from __future__ import annotations

import threading


class Admission:
    def __init__(self, workers: int, queue_size: int):
        self.capacity = workers + queue_size
        self._lock = threading.Lock()
        self._in_flight = 0

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def try_enter(self) -> bool:
        with self._lock:
            if self._in_flight >= self.capacity:
                return False
            self._in_flight += 1
            return True

    def leave(self) -> None:
        with self._lock:
            self._in_flight -= 1


class BodyLimitMiddleware:
    """Pure ASGI: refuse bodies over ``max_bytes`` with 413, by Content-Length when given and by
    counting otherwise, before the multipart parser buffers them.

    Counted bodies are answered from inside ``receive``: the 413 goes out at once and the app
    is told the client left. (Raising there does not work: FastAPI turns any exception raised
    while it reads a form into a 400.) Whatever the app sends after that is dropped."""

    def __init__(self, app, max_bytes: int):  # type: ignore[no-untyped-def]
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):  # type: ignore[no-untyped-def]
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await _send_413(send, self.max_bytes)
            return
        received = 0
        started = False  # the app has begun its answer
        refused = False  # we answered 413 in its place

        async def limited_receive():  # type: ignore[no-untyped-def]
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes and not started:
                    refused = True
                    await _send_413(send, self.max_bytes)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message):  # type: ignore[no-untyped-def]
            nonlocal started
            if refused:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        await self.app(scope, limited_receive, guarded_send)


async def _send_413(send, max_bytes: int) -> None:  # type: ignore[no-untyped-def]
    import json

    body = json.dumps(
        {
            "detail": f"request body is larger than the limit of {max_bytes} bytes "
            "(WARPGRASP_MAX_UPLOAD_MB)"
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
