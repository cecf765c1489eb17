"""Sync and async clients sharing one implementation of encoding, retries and errors (the
request is built and the response read by the same code; only the transport call differs)."""

from __future__ import annotations

import asyncio
import io
import json
import random
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np

from ..frames import CameraIntrinsics, RGBDFrame, encode_png, parse_pose
from ..results import PlaceRequest, PlaceResult, PredictOptions, PredictResult

ImageLike = Any  # numpy array, PIL image, path, or encoded bytes


class WarpgraspError(Exception):
    """The server refused or failed a request. ``status`` is the HTTP code (None: no answer),
    ``detail`` the server's message, ``field`` the input it names (when it names one)."""

    def __init__(
        self,
        status: int | None,
        detail: str,
        field: str | None = None,
        request_id: str | None = None,
    ):
        super().__init__(f"{status or 'no response'}: {detail}")
        self.status = status
        self.detail = detail
        self.field = field
        self.request_id = request_id


def _image_bytes(value: ImageLike, name: str, depth: bool) -> tuple[bytes, str]:
    if isinstance(value, (str, Path)):
        data = Path(value).read_bytes()
        return data, "image/jpeg" if str(value).lower().endswith((".jpg", ".jpeg")) else "image/png"
    if isinstance(value, (bytes, bytearray)):
        return bytes(value), "image/png"
    if isinstance(value, np.ndarray):
        if depth and value.dtype != np.uint16:
            raise TypeError(f"{name}: a depth array must be uint16 raw units, got {value.dtype}")
        if not depth and value.dtype != np.uint8:
            raise TypeError(f"{name}: a color array must be uint8 RGB, got {value.dtype}")
        return encode_png(value), "image/png"
    try:
        from PIL import Image

        if isinstance(value, Image.Image):
            buf = io.BytesIO()
            value.save(buf, format="PNG")
            return buf.getvalue(), "image/png"
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(
        f"{name}: expected a numpy array, PIL image, path or bytes, got {type(value).__name__}"
    )


def _camera_text(camera: CameraIntrinsics | Mapping[str, Any] | str | Path) -> str:
    if isinstance(camera, CameraIntrinsics):
        return json.dumps(camera.to_json())
    if isinstance(camera, Mapping):
        return json.dumps(dict(camera))
    if isinstance(camera, str) and camera.lstrip().startswith("{"):
        return camera  # camera.json's text
    path = Path(camera)
    if not path.is_file():
        raise FileNotFoundError(f"camera: {camera!r} is neither camera JSON text nor a file")
    return path.read_text()


class _Core:
    """Everything but the transport: request encoding, retry policy, response decoding."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None,
        timeout: float,
        max_retries: int,
        backoff_s: float,
        max_backoff_s: float,
    ):
        self.base_url = base_url.rstrip("/")
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout = timeout
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s

    def predict_request(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None,
        camera: Any,
        options: dict[str, Any],
    ) -> dict[str, Any]:
        if isinstance(color, RGBDFrame):
            frame = color
            color, depth, camera = frame.color, frame.depth, frame.camera
        if depth is None or camera is None:
            raise TypeError("predict needs color, depth and camera (or one RGBDFrame)")
        opts = PredictOptions(**options)  # validate here: a typo fails before the upload
        cb, ct = _image_bytes(color, "color", depth=False)
        db, _ = _image_bytes(depth, "depth", depth=True)
        return {
            "files": {"color": ("color.png", cb, ct), "depth": ("depth.png", db, "image/png")},
            "data": {
                "camera": _camera_text(camera),
                "options": opts.model_dump_json(exclude_defaults=True),
            },
        }

    def place_request(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None,
        camera: Any,
        request: dict[str, Any],
    ) -> dict[str, Any]:
        req = PlaceRequest(**request)  # validate here: a typo fails before the upload
        form = self.predict_request(color, depth, camera, {})
        form["data"] = {
            "camera": form["data"]["camera"],
            "request": req.model_dump_json(exclude_defaults=True),
        }
        return form

    def demonstration_request(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None,
        camera: Any,
        category: str,
        gripper_pose: Any,
        name: str,
        box: Any = None,
        pixel: Any = None,
        frame_of_pose: str = "camera",
        gripper: str = "robotiq_2f85",
    ) -> dict[str, Any]:
        """The POST /v1/demonstrations form. ``gripper_pose``: what the server takes (a 4x4
        matrix, a result's ``Pose`` or its dict), parsed here by the same parser, so a bad one
        fails before the upload (FrameError naming gripper_pose)."""
        req = self.predict_request(color, depth, camera, {})
        pose = parse_pose(gripper_pose, "gripper_pose")
        req["data"] = {
            "camera": req["data"]["camera"],
            "category": category,
            "gripper_pose": json.dumps(pose.tolist()),
            "name": name,
            "frame_of_pose": frame_of_pose,
            "gripper": gripper,
        }
        if box is not None:
            req["data"]["box"] = json.dumps([float(v) for v in box])
        if pixel is not None:
            req["data"]["pixel"] = json.dumps([int(v) for v in pixel])
        return req

    def place_demonstration_request(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None,
        camera: Any,
        child: str,
        parent: str,
        name: str,
        child_pixel: Any = None,
        parent_pixel: Any = None,
        motion: Any = None,
        pre_place: Any = None,
        frame_of_pose: str = "camera",
    ) -> dict[str, Any]:
        """The POST /v1/place-demonstrations form; ``motion`` is parsed here as the server
        parses it, so a bad one fails before the upload (FrameError naming motion)."""
        req = self.predict_request(color, depth, camera, {})
        data = {
            "camera": req["data"]["camera"],
            "child": child,
            "parent": parent,
            "name": name,
            "frame_of_pose": frame_of_pose,
        }
        if motion is not None:
            data["motion"] = json.dumps(parse_pose(motion, "motion").tolist())
        for key, value, kind in (
            ("child_pixel", child_pixel, int),
            ("parent_pixel", parent_pixel, int),
            ("pre_place", pre_place, float),
        ):
            if value is not None:
                data[key] = json.dumps([kind(v) for v in value])
        req["data"] = data
        return req

    def delay(self, attempt: int, response: httpx.Response | None) -> float | None:
        """Seconds to wait before retry number ``attempt`` (0-based), or None: do not retry."""
        if attempt >= self.max_retries:
            return None
        if response is not None:
            if response.status_code != 503:
                return None
            after = response.headers.get("retry-after", "")
            if after.replace(".", "", 1).isdigit():
                return min(float(after), self.max_backoff_s)
        return min(self.backoff_s * (2**attempt) * (1 + 0.25 * random.random()), self.max_backoff_s)

    def after_failure(self, attempt: int, method: str, exc: httpx.TransportError) -> float:
        """Seconds to wait before sending again after a transport failure; raises the
        WarpgraspError that says what happened when it is not to be sent again. Sent again
        only when the server cannot have the request: the connection was never made (refused,
        or timed out connecting), or the method is a read (GET, HEAD). A POST that went out
        and got no answer (a read timeout, the connection dropped mid-request) is not sent
        again: the server may be working on that frame, and a second copy would queue it
        twice."""
        never_sent = isinstance(exc, (httpx.ConnectError, httpx.ConnectTimeout))
        if never_sent or method in ("GET", "HEAD"):
            wait = self.delay(attempt, None)
            if wait is not None:
                return wait
            if never_sent:
                raise WarpgraspError(None, f"cannot reach {self.base_url}: {exc}") from exc
        raise self.no_answer(exc) from exc

    def no_answer(self, exc: httpx.TransportError) -> WarpgraspError:
        """The request went out and no answer came."""
        if isinstance(exc, httpx.TimeoutException):
            what = f"no answer from {self.base_url} within the {self.timeout} s timeout"
        else:
            what = f"the connection to {self.base_url} failed mid-request"
        return WarpgraspError(None, f"{what} ({type(exc).__name__}: {exc})")

    @staticmethod
    def decode(response: httpx.Response) -> dict[str, Any]:
        rid = response.headers.get("x-request-id")
        if response.status_code >= 400:
            try:
                body = response.json()
                detail, field = str(body.get("detail")), body.get("field")
            except (ValueError, AttributeError):
                detail, field = response.text[:500] or response.reason_phrase, None
            raise WarpgraspError(response.status_code, detail, field, rid)
        return response.json()


class Client:
    """Synchronous client. ``with Client("http://127.0.0.1:8000") as c: c.predict(frame)``."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout: float = 120.0,
        max_retries: int = 3,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ):
        self._core = _Core(base_url, api_key, timeout, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.Client(
            base_url=self._core.base_url,
            headers=self._core.headers,
            timeout=timeout,
            transport=transport,
        )

    def _send(self, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                wait = self._core.after_failure(attempt, method, exc)
            else:
                retry_in = self._core.delay(attempt, response)
                if retry_in is None:
                    return self._core.decode(response)
                wait = retry_in
            time.sleep(wait)
            attempt += 1

    def predict(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        **options: Any,
    ) -> PredictResult:
        """Objects in one frame. ``options``: classes, max_objects, include_mesh, mesh_format,
        include_mask, seed."""
        req = self._core.predict_request(color, depth, camera, options)
        return PredictResult.model_validate(self._send("POST", "/predict", **req))

    def place(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        child: str,
        parent: str,
        **request: Any,
    ) -> PlaceResult:
        """Where ``child`` goes on ``parent`` in one frame: ``place(frame, child="mug",
        parent="mug_tree")``. ``request``: child_id, parent_id, demonstration, refine, seed."""
        req = self._core.place_request(
            color, depth, camera, {"child": child, "parent": parent, **request}
        )
        return PlaceResult.model_validate(self._send("POST", "/v1/place", **req))

    def models(self) -> dict[str, Any]:
        return self._send("GET", "/v1/models")

    def add_demonstration(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        category: str,
        gripper_pose: Any,
        name: str,
        box: Any = None,
        pixel: Any = None,
        frame_of_pose: str = "camera",
        gripper: str = "robotiq_2f85",
    ) -> dict[str, Any]:
        """Record a one-shot grasp demonstration (POST /v1/demonstrations): the gripper pose
        at grasp time on the object in ``box`` / at ``pixel``; a grasp's ``pose`` from a
        result goes in as it is. Returns the recorded demonstration."""
        req = self._core.demonstration_request(
            color, depth, camera, category, gripper_pose, name, box, pixel, frame_of_pose, gripper
        )
        return self._send("POST", "/v1/demonstrations", **req)

    def demonstrations(self) -> list[dict[str, Any]]:
        """The user's demonstrations on the server."""
        return list(self._send("GET", "/v1/demonstrations")["demonstrations"])

    def delete_demonstration(self, name: str) -> None:
        self._send("DELETE", f"/v1/demonstrations/{quote(name, safe='')}")

    def add_place_demonstration(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        child: str,
        parent: str,
        name: str,
        child_pixel: Any = None,
        parent_pixel: Any = None,
        motion: Any = None,
        pre_place: Any = None,
        frame_of_pose: str = "camera",
    ) -> dict[str, Any]:
        """Record a placement demonstration (POST /v1/place-demonstrations): the frame shows
        the child placed on the parent, or, with ``motion`` (4x4: where the child goes from
        where it is), the moment before. Returns the recorded demonstration."""
        req = self._core.place_demonstration_request(
            color, depth, camera, child, parent, name, child_pixel, parent_pixel, motion,
            pre_place, frame_of_pose,
        )  # fmt: skip
        return self._send("POST", "/v1/place-demonstrations", **req)

    def place_demonstrations(self) -> list[dict[str, Any]]:
        """Every placement demonstration on the server, bundled and the user's."""
        return list(self._send("GET", "/v1/place-demonstrations")["place_demonstrations"])

    def delete_place_demonstration(self, name: str) -> None:
        self._send("DELETE", f"/v1/place-demonstrations/{quote(name, safe='')}")

    def health(self) -> bool:
        try:
            return self._http.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncClient:
    """Asynchronous client with the same methods as :class:`Client`, awaited."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout: float = 120.0,
        max_retries: int = 3,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ):
        self._core = _Core(base_url, api_key, timeout, max_retries, backoff_s, max_backoff_s)
        self._http = httpx.AsyncClient(
            base_url=self._core.base_url,
            headers=self._core.headers,
            timeout=timeout,
            transport=transport,
        )

    async def _send(self, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
        attempt = 0
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                wait = self._core.after_failure(attempt, method, exc)
            else:
                retry_in = self._core.delay(attempt, response)
                if retry_in is None:
                    return self._core.decode(response)
                wait = retry_in
            await asyncio.sleep(wait)
            attempt += 1

    async def predict(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        **options: Any,
    ) -> PredictResult:
        req = self._core.predict_request(color, depth, camera, options)
        return PredictResult.model_validate(await self._send("POST", "/predict", **req))

    async def place(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        child: str,
        parent: str,
        **request: Any,
    ) -> PlaceResult:
        req = self._core.place_request(
            color, depth, camera, {"child": child, "parent": parent, **request}
        )
        return PlaceResult.model_validate(await self._send("POST", "/v1/place", **req))

    async def models(self) -> dict[str, Any]:
        return await self._send("GET", "/v1/models")

    async def add_demonstration(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        category: str,
        gripper_pose: Any,
        name: str,
        box: Any = None,
        pixel: Any = None,
        frame_of_pose: str = "camera",
        gripper: str = "robotiq_2f85",
    ) -> dict[str, Any]:
        req = self._core.demonstration_request(
            color, depth, camera, category, gripper_pose, name, box, pixel, frame_of_pose, gripper
        )
        return await self._send("POST", "/v1/demonstrations", **req)

    async def demonstrations(self) -> list[dict[str, Any]]:
        return list((await self._send("GET", "/v1/demonstrations"))["demonstrations"])

    async def delete_demonstration(self, name: str) -> None:
        await self._send("DELETE", f"/v1/demonstrations/{quote(name, safe='')}")

    async def add_place_demonstration(
        self,
        color: ImageLike | RGBDFrame,
        depth: ImageLike | None = None,
        camera: Any = None,
        *,
        child: str,
        parent: str,
        name: str,
        child_pixel: Any = None,
        parent_pixel: Any = None,
        motion: Any = None,
        pre_place: Any = None,
        frame_of_pose: str = "camera",
    ) -> dict[str, Any]:
        """Record a placement demonstration (POST /v1/place-demonstrations): the frame shows
        the child placed on the parent, or, with ``motion`` (4x4: where the child goes from
        where it is), the moment before. Returns the recorded demonstration."""
        req = self._core.place_demonstration_request(
            color, depth, camera, child, parent, name, child_pixel, parent_pixel, motion,
            pre_place, frame_of_pose,
        )  # fmt: skip
        return await self._send("POST", "/v1/place-demonstrations", **req)

    async def place_demonstrations(self) -> list[dict[str, Any]]:
        """Every placement demonstration on the server, bundled and the user's."""
        return list((await self._send("GET", "/v1/place-demonstrations"))["place_demonstrations"])

    async def delete_place_demonstration(self, name: str) -> None:
        await self._send("DELETE", f"/v1/place-demonstrations/{quote(name, safe='')}")

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
