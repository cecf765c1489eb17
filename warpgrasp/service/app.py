"""The FastAPI application. Models load once at start-up (lifespan); ``/readyz`` says when.

``POST /predict`` runs the pipeline in a bounded worker pool off the event loop; admission is
bounded too (503 + Retry-After beyond it), every request has a deadline (504), bodies are
limited (413), and malformed input gets a 4xx whose ``detail`` names the field.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import hmac
import json
import logging
import re
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError

from .. import __version__
from ..frames import (
    CameraIntrinsics,
    FrameError,
    RGBDFrame,
    decode_color,
    decode_depth,
    parse_pose,
)
from ..pipelines.placement import PlacementError
from ..results import PlaceRequest, PlaceResult, PredictOptions, PredictResult
from ..settings import Settings
from ..viewer import UPLOAD_PAGE
from .limits import Admission, BodyLimitMiddleware
from .metrics import Metrics

log = logging.getLogger("warpgrasp.service")

# No data behind these: the viewer's upload page and its bundled script load without a key
# (a browser cannot send a bearer header for a page or a <script>); POST /viewer needs it.
REQUEST_ID = re.compile(r"[A-Za-z0-9._:-]{1,128}")
PUBLIC_GETS = {"/healthz", "/viewer", "/viewer/plotly.min.js"}


PipelineBuilder = Callable[[Settings, str], tuple[dict[str, Any], Any]]
"""``(settings, device) -> (shape models by name, pipeline)``: what start-up loads. The default
(``factory.load_pipeline``) loads the bundled zoo and the configured backends; tests pass a
stub pipeline."""


class ServiceState:
    """What the running service holds: settings, loaded models and pipeline, readiness."""

    def __init__(self, settings: Settings, build: PipelineBuilder | None = None):
        self.settings = settings
        if build is None:  # imported here: the models' code loads only when a service starts
            from ..pipelines.factory import load_pipeline

            build = load_pipeline
        self.build: PipelineBuilder = build
        self.ready = False
        self.shape_models: dict[str, Any] = {}
        self.device = "cpu"
        self.pipeline: Any = None
        self.pool: ThreadPoolExecutor | None = None
        self.admission = Admission(settings.workers, settings.queue_size)
        self.latency_s = 1.0  # running mean of /predict time, for an honest Retry-After
        self.metrics = Metrics()
        self.demos: Any = None  # the DemonstrationStore, once loaded
        self.demos_seen: tuple[Any, ...] | None = None  # its signature the pipeline holds
        self.place_demos: Any = None  # the placement demonstrations' store, once loaded
        self.place_demos_seen: tuple[Any, ...] | None = None

    def start_pool(self) -> ThreadPoolExecutor:
        self.pool = ThreadPoolExecutor(
            max_workers=self.settings.workers, thread_name_prefix="warpgrasp-worker"
        )
        return self.pool

    def load(self) -> None:
        """Run on a worker of ``pool``: the thread that builds the pipeline's tensors should be
        one that runs it (measured: a pipeline built on another thread predicted tabletop_04
        in 7.2-7.9 s instead of 3.4-4.6 s, every torch op of the worker slower)."""
        from ..pipelines.demonstrations import DemonstrationStore
        from ..pipelines.place_demonstrations import placement_store

        self.device = self.settings.resolved_device()
        self.shape_models, self.pipeline = self.build(self.settings, self.device)

        self.demos = DemonstrationStore(self.settings.demonstrations_dir)
        self.place_demos = placement_store(self.settings.demonstrations_dir)
        self.sync_demonstrations()
        self.warm_up()
        # what is loaded now lives as long as the service: out of the collector's sight, a
        # full collection no longer walks it (measured on tabletop_00: one /predict in three
        # ran a full collection of 280,000 objects, 100-110 ms; 3-5 ms once frozen)
        gc.collect()
        gc.freeze()
        self.ready = True

    def sync_demonstrations(self) -> None:
        """Give the pipeline the folder's demonstrations when they changed since it last got
        them: another replica or ``warpgrasp demo add`` may have written there (one listing
        of a small folder, well under a millisecond)."""
        seen = self.demos.signature()
        if seen != self.demos_seen:
            self.pipeline.set_user_demonstrations(self.demos.list())
            self.demos_seen = seen
        seen = self.place_demos.signature()
        if seen != self.place_demos_seen:
            self.pipeline.set_user_placements(self.place_demos.list())
            self.place_demos_seen = seen

    def warm_up(self) -> None:
        """One rendered frame through the pipeline before the service says it is ready: first
        calls pay one-time costs that the first robot request should not (measured on
        tabletop_00: first segmentation 1.2 s, later ones 0.19 s). A failure is logged, not
        fatal: the service still answers, and its errors then name the problem."""
        t0 = time.perf_counter()
        try:
            self.pipeline.predict(warm_up_frame())
        except Exception as exc:  # reported, and the service goes on
            log.warning(json.dumps({"event": "warm-up failed", "error": repr(exc)}))
            return
        log.info(json.dumps({"event": "warm-up", "seconds": round(time.perf_counter() - t0, 2)}))


@functools.cache
def warm_up_frame() -> RGBDFrame:
    """The rendered frame of the warm-up, made once a process: rendering it took 0.5 s of
    every start-up (the fast tests start the app dozens of times)."""
    from ..synthetic import tabletop_scene

    return tabletop_scene(["mug", "bowl"], seed=0).frame


# The frame's three form fields, as /predict and /v1/place take them
ColorUpload = Annotated[UploadFile, File(description="PNG or JPEG, 8-bit RGB")]
DepthUpload = Annotated[UploadFile, File(description="16-bit PNG aligned to color, 0 = no reading")]
CameraText = Annotated[
    str, Form(description="camera.json text: width, height, fx, fy, cx, cy, depth_scale")
]


async def _decode_frame(color: bytes, depth: bytes, camera: CameraIntrinsics) -> RGBDFrame:
    """The uploaded images as a frame, decoded off the event loop: a 640x480 pair takes 15-20
    ms and an image at the pixel limit far longer, time in which /healthz and every other
    request would wait (measured on tabletop_00's PNGs)."""
    return await asyncio.to_thread(
        lambda: RGBDFrame(decode_color(color), decode_depth(depth), camera)
    )


async def _uploaded_frame(
    color: UploadFile, depth: UploadFile, camera: str
) -> RGBDFrame | JSONResponse:
    """The frame of an upload's three form fields, or the 422 naming the one at fault."""
    try:
        return await _decode_frame(
            await color.read(), await depth.read(), CameraIntrinsics.from_json(camera)
        )
    except FrameError as exc:
        return _error(422, str(exc), exc.field.split(".")[0])


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float as None: JSON has no infinity or NaN, and a
    JSONResponse holding one fails (a demonstration file written before self_error_mm was
    recorded as None holds ``Infinity``)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _loading() -> JSONResponse:
    """503 for a request that needs what start-up has not loaded yet."""
    return _error(503, "the service is still loading its models", headers={"Retry-After": "2"})


def _error(
    status: int, detail: str, field: str | None = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    body: dict[str, Any] = {"detail": detail}
    if field:
        body["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


def app_state(app: Any) -> ServiceState:
    """The ServiceState of an app that ``create_app`` made (it sits inside the body limit)."""
    return app.app.state.warpgrasp  # type: ignore[no-any-return]


def create_app(settings: Settings | None = None, build: PipelineBuilder | None = None) -> FastAPI:
    state = ServiceState(settings or Settings(), build)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        t0 = time.perf_counter()
        await asyncio.get_running_loop().run_in_executor(state.start_pool(), state.load)
        log.info(
            json.dumps(
                {
                    "event": "ready",
                    "seconds": round(time.perf_counter() - t0, 2),
                    "shape_models": len(state.shape_models),
                    "device": state.device,
                }
            )
        )
        yield
        state.ready = False
        if state.pool is not None:
            state.pool.shutdown(wait=True)  # in-flight work finishes before the process exits

    app = FastAPI(
        title="warpgrasp",
        version=__version__,
        lifespan=lifespan,
        description="Grasp perception from one RGB-D frame: objects, meshes, poses, grasps.",
    )
    app.state.warpgrasp = state

    @app.middleware("http")
    async def request_context(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        # a caller's id is kept when it is a plain token (it goes into every log line and back
        # in the response); anything else gets a fresh one
        given = request.headers.get("x-request-id", "")
        rid = given if REQUEST_ID.fullmatch(given) else uuid.uuid4().hex[:16]
        t0 = time.perf_counter()
        key = state.settings.api_key
        public = request.method in ("GET", "HEAD") and request.url.path in PUBLIC_GETS
        if key and not public:
            auth = request.headers.get("authorization", "")
            token = auth[7:] if auth.lower().startswith("bearer ") else ""
            if not hmac.compare_digest(token.encode(), key.encode()):
                response: Response = _error(
                    401,
                    "missing or wrong API key: send 'Authorization: Bearer <key>'",
                    headers={"WWW-Authenticate": "Bearer"},
                )
                response.headers["X-Request-ID"] = rid
                state.metrics.requests.labels(request.url.path, "401").inc()
                return response
        response = await call_next(request)
        response.headers["X-Request-ID"] = rid
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        state.metrics.requests.labels(path, str(response.status_code)).inc()
        state.metrics.latency.labels(path).observe(time.perf_counter() - t0)
        if response.status_code >= 400:
            state.metrics.errors.labels(str(response.status_code)).inc()
        log.info(
            json.dumps(
                {
                    "request_id": rid,
                    "method": request.method,
                    "path": request.url.path,
                    "status": response.status_code,
                    "ms": round((time.perf_counter() - t0) * 1000, 1),
                }
            )
        )
        return response

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        first = errs[0] if errs else {"loc": [], "msg": "invalid request"}
        loc = [str(x) for x in first.get("loc", []) if x not in ("body", "query")]
        field = loc[0] if loc else None
        return _error(422, f"{field or 'request'}: {first.get('msg')}", field)

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict[str, str]:
        """Liveness: the process answers."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    def readyz() -> JSONResponse:
        """Readiness: models are loaded and requests will be served."""
        if not state.ready:
            return JSONResponse(
                {"status": "loading"}, status_code=503, headers={"Retry-After": "1"}
            )
        return JSONResponse({"status": "ready"})

    @app.get("/v1/models", tags=["models"])
    def models() -> dict[str, Any]:
        """The category models and backends this server runs."""
        if state.ready:
            state.sync_demonstrations()
        return {
            "shape_models": [
                {
                    "name": n,
                    "points": m.num_points,
                    "vertices": m.num_vertices,
                    "components": m.num_components,
                    "size_prior_m": m.metadata.get("size_prior_m"),
                }
                for n, m in sorted(state.shape_models.items())
            ],
            # per category, every demonstration its grasps are transferred from (bundled and
            # the user's): what a robot team checks before trusting a category's grasps
            "demonstrations": {
                cat: [
                    {"name": d.name, "source": d.metadata.get("source", "bundled")} for d in demos
                ]
                for cat, demos in sorted(state.pipeline.grasps.demos.items())
            }
            if state.pipeline
            else {},
            "gripper": state.pipeline.grasps.gripper.to_json() if state.pipeline else None,
            "detector": state.settings.detector,
            "segmenter": state.settings.segmenter,
            "device": state.device,
            "version": __version__,
        }

    @app.get("/metrics", tags=["health"])
    def metrics() -> Response:
        """Prometheus metrics."""
        state.metrics.queue_depth.set(state.admission.in_flight)
        return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/predict",
        response_model=PredictResult,
        tags=["predict"],
        responses={
            413: {"description": "upload too large"},
            422: {"description": "malformed input"},
            503: {"description": "overloaded or not ready; retry after Retry-After seconds"},
            504: {"description": "deadline exceeded"},
        },
    )
    async def predict(
        color: ColorUpload,
        depth: DepthUpload,
        camera: CameraText,
        options: Annotated[
            str | None,
            Form(
                description="JSON: classes, max_objects, include_mesh, "
                "mesh_format, include_mask, seed"
            ),
        ] = None,
    ) -> Response:
        """Objects in one RGB-D frame, with meshes and poses. Form fields as in the README."""
        outcome = await _run_predict(await color.read(), await depth.read(), camera, options)
        if isinstance(outcome, Response):
            return outcome
        return Response(outcome[1].model_dump_json(), media_type="application/json")

    async def _run_predict(
        color: bytes,
        depth: bytes,
        camera: str,
        options: str | None,
        force: dict[str, Any] | None = None,
    ) -> Response | tuple[RGBDFrame, PredictResult]:
        """Validate, admit, run in the pool: the frame and its result, or the error response.
        ``force`` overrides options (the viewer always wants masks and meshes)."""
        if not state.ready or state.pipeline is None or state.pool is None:
            return _loading()
        state.sync_demonstrations()
        try:
            opts = PredictOptions.model_validate_json(options) if options else PredictOptions()
            if force:
                opts = opts.model_copy(update=force)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(x) for x in err.get("loc", ()))
            return _error(
                422, f"options{'.' + where if where else ''}: {err.get('msg')}", "options"
            )
        try:
            frame = await _decode_frame(color, depth, CameraIntrinsics.from_json(camera))
        except FrameError as exc:
            return _error(422, str(exc), exc.field.split(".")[0])
        outcome = await _in_pool(state.pipeline.predict, frame, opts)
        if isinstance(outcome, Response):
            return outcome
        result: PredictResult = outcome
        for name, ms in result.timings_ms.items():
            state.metrics.stage.labels(name.removesuffix("_ms")).observe(ms / 1000)
        for obj in result.objects:
            state.metrics.objects.labels(obj.label).inc()
        return frame, result

    async def _in_pool(work: Callable[..., Any], *args: Any) -> Any:
        """Admit, run ``work(*args)`` in the worker pool within the deadline: its result, or
        the error response (503 busy, 504 deadline, 422 for a placement that cannot be
        served, 500)."""
        if not state.admission.try_enter():
            wait = max(1, int(np.ceil(state.latency_s)))
            return _error(
                503,
                "server busy: all workers and queue slots are taken",
                headers={"Retry-After": str(wait)},
            )
        t_start = time.perf_counter()
        loop = asyncio.get_running_loop()
        try:
            future = loop.run_in_executor(state.pool, work, *args)
        except BaseException:
            state.admission.leave()
            raise
        # the slot is the worker's until the work is done, not until the client stops waiting:
        # a worker thread cannot be stopped, and work given up on still occupies it (freed at
        # the deadline instead, timed-out work piled up in the pool's unbounded queue)
        future.add_done_callback(lambda _: state.admission.leave())
        try:
            result = await asyncio.wait_for(asyncio.shield(future), state.settings.deadline_s)
        except asyncio.TimeoutError:
            return _error(
                504, f"deadline of {state.settings.deadline_s} s exceeded (WARPGRASP_DEADLINE_S)"
            )
        except PlacementError as exc:
            return _error(422, str(exc), exc.field)
        except Exception:
            log.exception("%s failed", getattr(work, "__name__", "work"))
            return _error(
                500, "internal error while processing the frame; the request id is in X-Request-ID"
            )
        state.latency_s = 0.8 * state.latency_s + 0.2 * (time.perf_counter() - t_start)
        return result

    @app.post(
        "/v1/place",
        response_model=PlaceResult,
        tags=["place"],
        responses={
            413: {"description": "upload too large"},
            422: {"description": "malformed input, or a child or parent not in the frame"},
            503: {"description": "overloaded or not ready; retry after Retry-After seconds"},
            504: {"description": "deadline exceeded"},
        },
    )
    async def place(
        color: ColorUpload,
        depth: DepthUpload,
        camera: CameraText,
        request: Annotated[
            str,
            Form(
                description="JSON: child, parent, child_id, parent_id, demonstration, refine, seed"
            ),
        ],
    ) -> Response:
        """Where the child goes on the parent in one RGB-D frame, with the gripper's pick,
        place and pre-place poses (interaction warping of a placement demonstration)."""
        outcome = await _run_place(color, depth, camera, request)
        if isinstance(outcome, Response):
            return outcome
        return Response(outcome[1].model_dump_json(), media_type="application/json")

    async def _run_place(
        color: UploadFile, depth: UploadFile, camera: str, request: str
    ) -> Response | tuple[RGBDFrame, PlaceResult]:
        """Validate, admit, run in the pool: the frame and its placement, or the error."""
        if not state.ready or state.pipeline is None or state.pool is None:
            return _loading()
        try:
            req = PlaceRequest.model_validate_json(request)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(x) for x in err.get("loc", ()))
            return _error(
                422, f"request{'.' + where if where else ''}: {err.get('msg')}", "request"
            )
        upload = await _uploaded_frame(color, depth, camera)
        if isinstance(upload, JSONResponse):
            return upload
        state.sync_demonstrations()
        outcome = await _in_pool(state.pipeline.place, upload, req)
        if isinstance(outcome, Response):
            return outcome
        return upload, outcome

    @app.post("/viewer/place", tags=["viewer"], response_class=HTMLResponse)
    async def viewer_place(
        color: ColorUpload,
        depth: DepthUpload,
        camera: CameraText,
        request: Annotated[str, Form(description="JSON, as for /v1/place")],
    ) -> Response:
        """A placement as the HTML view: both objects, the child where it goes, the gripper
        at its grasp, place and pre-place poses."""
        from ..viewer import render_place_html

        outcome = await _run_place(color, depth, camera, request)
        if isinstance(outcome, Response):
            return outcome
        frame, result = outcome
        page = await asyncio.get_running_loop().run_in_executor(
            None,
            lambda: render_place_html(
                frame, result, "/viewer/plotly.min.js", gripper=state.pipeline.grasps.gripper
            ),
        )
        return HTMLResponse(page)

    @app.get("/viewer", tags=["viewer"], response_class=HTMLResponse)
    def viewer_form() -> HTMLResponse:
        """A page where a person uploads a frame and sees the answer drawn."""
        return HTMLResponse(UPLOAD_PAGE)

    @app.get("/viewer/plotly.min.js", tags=["viewer"], include_in_schema=False)
    def viewer_js() -> Response:
        from plotly.offline import get_plotlyjs

        return Response(
            get_plotlyjs(),
            media_type="text/javascript",
            headers={"Cache-Control": "public, max-age=86400"},
        )

    @app.post("/viewer", tags=["viewer"], response_class=HTMLResponse)
    async def viewer(
        color: Annotated[UploadFile, File(description="PNG or JPEG, 8-bit RGB")],
        depth: Annotated[UploadFile, File(description="16-bit PNG aligned to color")],
        camera: Annotated[UploadFile, File(description="camera.json")],
        options: Annotated[str | None, Form(description="JSON options, as for /predict")] = None,
    ) -> Response:
        """The prediction for one frame as the HTML view (masks, boxes, meshes, grippers)."""
        from ..viewer import render_html

        try:
            camera_text = (await camera.read()).decode()
        except UnicodeDecodeError:
            return _error(422, "camera: camera.json must be UTF-8 JSON text", "camera")
        outcome = await _run_predict(
            await color.read(),
            await depth.read(),
            camera_text,
            options,
            force={"include_mask": True, "include_mesh": True, "mesh_format": "json"},
        )
        if isinstance(outcome, Response):
            return outcome
        frame, result = outcome
        page = await asyncio.get_running_loop().run_in_executor(
            None,
            lambda: render_html(
                frame, result, "/viewer/plotly.min.js", gripper=state.pipeline.grasps.gripper
            ),
        )
        return HTMLResponse(page)

    def _demo_json(d: Any) -> dict[str, Any]:
        return _finite(
            {
                "name": d.name,
                "category": d.category,
                "gripper": d.gripper,
                "width_m": d.width_m,
                "held_points": len(d.canonical_indices),
                **{k: v for k, v in d.metadata.items() if k != "name"},
            }
        )

    @app.get("/v1/demonstrations", tags=["demonstrations"])
    def list_demonstrations() -> dict[str, Any]:
        """The user's demonstrations (the bundled ones are listed by /v1/models)."""
        if not state.ready:
            return {"demonstrations": []}
        return {"demonstrations": [_demo_json(d) for d in state.demos.list()]}

    @app.post(
        "/v1/demonstrations",
        tags=["demonstrations"],
        status_code=201,
        responses={409: {"description": "a demonstration of that name exists"}},
    )
    async def add_demonstration(
        color: Annotated[UploadFile, File(description="PNG or JPEG, 8-bit RGB")],
        depth: Annotated[UploadFile, File(description="16-bit PNG aligned to color")],
        camera: Annotated[str, Form(description="camera.json text")],
        category: Annotated[str, Form(description="the object's category, e.g. mug")],
        gripper_pose: Annotated[
            str,
            Form(
                description="gripper pose at grasp time, JSON: a 4x4 matrix or a pose object "
                "(a grasp's `pose` from /predict)"
            ),
        ],
        name: Annotated[str, Form(description="a name for the demonstration")],
        box: Annotated[str | None, Form(description="[x0, y0, x1, y1] around the object")] = None,
        pixel: Annotated[str | None, Form(description="[x, y] on the object")] = None,
        frame_of_pose: Annotated[
            str, Form(description="camera | world (needs extrinsics)")
        ] = "camera",
        gripper: Annotated[str, Form(description="robotiq_2f85 | franka_hand")] = "robotiq_2f85",
    ) -> JSONResponse:
        """Record a one-shot grasp demonstration; from then on /predict transfers it."""
        from ..models.grasping.demonstration import DemonstrationError
        from ..pipelines.demonstrations import record_demonstration

        if not state.ready:
            return _loading()
        try:
            pose = parse_pose(json.loads(gripper_pose), "gripper_pose")
        except json.JSONDecodeError as exc:
            return _error(422, f"gripper_pose: not valid JSON ({exc})", "gripper_pose")
        except FrameError as exc:
            return _error(422, str(exc), "gripper_pose")
        try:
            box_v = tuple(float(v) for v in json.loads(box)) if box else None
            pixel_v = tuple(int(v) for v in json.loads(pixel)) if pixel else None
        except (json.JSONDecodeError, TypeError, ValueError) as exc:
            return _error(
                422, f"box/pixel: not valid JSON numbers ({exc})", "box" if box else "pixel"
            )
        if box_v is not None and len(box_v) != 4:
            return _error(422, "box: must be [x0, y0, x1, y1]", "box")
        if pixel_v is not None and len(pixel_v) != 2:
            return _error(422, "pixel: must be [x, y]", "pixel")
        if frame_of_pose not in ("camera", "world"):
            return _error(422, "frame_of_pose: must be camera or world", "frame_of_pose")
        upload = await _uploaded_frame(color, depth, camera)
        if isinstance(upload, JSONResponse):
            return upload
        frame = upload
        if any(d.name == name for d in state.demos.list()):
            return _error(409, f"name: a demonstration {name!r} exists; DELETE it first", "name")
        if not state.admission.try_enter():
            return _error(503, "server busy", headers={"Retry-After": "1"})
        try:
            demo = await asyncio.get_running_loop().run_in_executor(
                state.pool,
                lambda: record_demonstration(
                    state.pipeline,
                    frame,
                    category,
                    pose,
                    name,
                    box_v,  # type: ignore[arg-type]
                    pixel_v,
                    gripper,
                    frame_of_pose == "world",
                ),
            )  # type: ignore[arg-type]
            state.demos.save(demo)
        except (DemonstrationError, ValueError) as exc:
            return _error(422, str(exc), "demonstration")
        finally:
            state.admission.leave()
        state.sync_demonstrations()
        return JSONResponse(_demo_json(demo), status_code=201)

    @app.delete("/v1/demonstrations/{name}", tags=["demonstrations"])
    def delete_demonstration(name: str) -> JSONResponse:
        from ..models.grasping.demonstration import DemonstrationError

        if not state.ready:  # the store and the pipeline exist only once loading is done
            return _loading()
        try:
            gone = state.demos.delete(name)
        except DemonstrationError as exc:
            return _error(422, str(exc), "name")
        if not gone:
            return _error(404, f"no demonstration named {name!r}", "name")
        state.sync_demonstrations()
        return JSONResponse({"deleted": name})

    def _place_demo_json(d: Any) -> dict[str, Any]:
        return _finite(
            {
                "name": d.name,
                "child": d.child,
                "parent": d.parent,
                "points": d.num_points,
                "source": d.metadata.get("source", "bundled"),
                **{k: v for k, v in d.metadata.items() if k not in ("name", "source")},
            }
        )

    @app.get("/v1/place-demonstrations", tags=["place"])
    def list_place_demonstrations() -> dict[str, Any]:
        """Every placement demonstration /v1/place chooses from: the bundled ones, then the
        user's (``source`` says which)."""
        if not state.ready:
            return {"place_demonstrations": []}
        state.sync_demonstrations()
        return {
            "place_demonstrations": [_place_demo_json(d) for d in state.pipeline.all_placements()]
        }

    @app.post(
        "/v1/place-demonstrations",
        tags=["place"],
        status_code=201,
        responses={
            409: {"description": "a placement demonstration of that name exists"},
            422: {"description": "malformed input, or a child or parent not in the frame"},
        },
    )
    async def add_place_demonstration(
        color: ColorUpload,
        depth: DepthUpload,
        camera: CameraText,
        child: Annotated[str, Form(description="the child's category: mug, bowl, bottle")],
        parent: Annotated[str, Form(description="the parent's category: mug_tree, mug, open_box")],
        name: Annotated[str, Form(description="a name for the demonstration")],
        child_pixel: Annotated[str | None, Form(description="[x, y] on the child")] = None,
        parent_pixel: Annotated[str | None, Form(description="[x, y] on the parent")] = None,
        motion: Annotated[
            str | None,
            Form(
                description="JSON 4x4 or pose object: the child's motion from where the frame "
                "shows it to its placement; leave out when the frame shows it placed"
            ),
        ] = None,
        pre_place: Annotated[
            str | None,
            Form(description="[x, y, z] metres: where the last motion starts, from the placement"),
        ] = None,
        frame_of_pose: Annotated[
            str, Form(description="camera | world (needs extrinsics): the frame of motion")
        ] = "camera",
    ) -> Response:
        """Record a placement demonstration from one frame; from then on /v1/place chooses
        between it and the others of its task (or uses it by name)."""
        from ..pipelines.place_demonstrations import record_place_demonstration

        if not state.ready:
            return _loading()
        parsed: dict[str, Any] = {}
        for field, text, size in (
            ("child_pixel", child_pixel, 2),
            ("parent_pixel", parent_pixel, 2),
            ("pre_place", pre_place, 3),
        ):
            if text is None:
                continue
            try:
                value = json.loads(text)
                if not isinstance(value, list) or len(value) != size:
                    raise ValueError(f"need a list of {size} numbers")
                parsed[field] = [int(v) if size == 2 else float(v) for v in value]
            except (json.JSONDecodeError, TypeError, ValueError) as exc:
                return _error(422, f"{field}: need a JSON list of {size} numbers ({exc})", field)
        try:
            motion_v = json.loads(motion) if motion is not None else None
        except json.JSONDecodeError as exc:
            return _error(422, f"motion: not valid JSON ({exc})", "motion")
        if frame_of_pose not in ("camera", "world"):
            return _error(422, "frame_of_pose: must be camera or world", "frame_of_pose")
        upload = await _uploaded_frame(color, depth, camera)
        if isinstance(upload, JSONResponse):
            return upload
        frame = upload
        if any(d.name == name for d in state.pipeline.all_placements()):
            return _error(
                409, f"name: a placement demonstration {name!r} exists; DELETE it first", "name"
            )
        try:
            state.place_demos.check_name(name)
        except ValueError as exc:
            return _error(422, str(exc), "name")

        def record() -> Any:
            demo = record_place_demonstration(
                state.pipeline, frame, child, parent, name,
                tuple(parsed["child_pixel"]) if "child_pixel" in parsed else None,
                tuple(parsed["parent_pixel"]) if "parent_pixel" in parsed else None,
                motion_v, parsed.get("pre_place"), frame_of_pose == "world",
            )  # fmt: skip
            state.place_demos.save(demo)
            return demo

        outcome = await _in_pool(record)
        if isinstance(outcome, Response):
            return outcome
        state.sync_demonstrations()
        return JSONResponse(_place_demo_json(outcome), status_code=201)

    @app.delete("/v1/place-demonstrations/{name}", tags=["place"])
    def delete_place_demonstration(name: str) -> JSONResponse:
        if not state.ready:
            return _loading()
        bundled = [d for d in state.pipeline.all_placements() if d.metadata.get("source") != "user"]
        if any(d.name == name for d in bundled):
            return _error(409, f"{name!r} is a bundled placement demonstration", "name")
        try:
            gone = state.place_demos.delete(name)
        except ValueError as exc:
            return _error(422, str(exc), "name")
        if not gone:
            return _error(404, f"no placement demonstration named {name!r}", "name")
        state.sync_demonstrations()
        return JSONResponse({"deleted": name})

    return BodyLimitMiddleware(app, int(state.settings.max_upload_mb * 1024 * 1024))  # type: ignore[return-value]
