"""``warpgrasp serve --ray``: the service's own FastAPI app (same endpoints, contract, errors and
auth) as the replicas of one Ray Serve deployment.

Each replica runs one frame at a time (``max_ongoing_requests=1``: a second frame would only
share the replica's cores with the first). Frames beyond that wait in Serve's bounded queue;
past it Serve answers 503 with a Retry-After of one frame's time, as the plain service does.
A replica's start-up is the app's own: the pipeline is built and warmed on the replica's worker
thread (a pipeline built on another thread ran every frame about 2x slower), and the replica
reports healthy only while its models are loaded and its worker is alive."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..settings import Settings
from .cluster import import_ray

APP_NAME = "warpgrasp"
DEPLOYMENT_NAME = "warpgrasp"


@dataclass(frozen=True)
class ServeOptions:
    """How many replicas and how big. ``autoscale`` (min, max) replaces ``replicas``:
    Serve adds a replica while replicas average more than one frame in hand."""

    replicas: int = 1
    autoscale: tuple[int, int] | None = None
    replica_cpus: float = 1.0
    host: str = "127.0.0.1"
    port: int = 8000
    # Retry-After on Serve's 503 (seconds): about one frame's time on one core
    retry_after_s: float = 3.0

    def __post_init__(self) -> None:
        if self.replicas < 1:
            raise ValueError("--replicas must be at least 1")
        if self.autoscale is not None:
            lo, hi = self.autoscale
            if not 0 <= lo <= hi or hi < 1:
                raise ValueError(
                    f"--autoscale MIN:MAX needs 0 <= MIN <= MAX, MAX >= 1, got {lo}:{hi}"
                )
        if not self.replica_cpus > 0:
            raise ValueError("--replica-cpus must be positive")

    @property
    def torch_threads(self) -> int:
        """Threads for torch in a replica: its CPUs. Ray sets OMP_NUM_THREADS from an actor's
        num_cpus (1 unless asked); torch is told explicitly so that the two never disagree."""
        return max(1, math.floor(self.replica_cpus))


def parse_autoscale(text: str) -> tuple[int, int]:
    """``MIN:MAX`` as two integers, or a ValueError naming the flag."""
    try:
        lo, hi = (int(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--autoscale must be MIN:MAX, e.g. 1:4, got {text!r}") from None
    return lo, hi


class _Replica:
    """One replica: the app built from the driver's settings, in the replica's process."""

    def __init__(self, settings_json: str, torch_threads: int):
        import ray
        import torch
        from ray import serve

        from ..service.app import app_state, create_app

        torch.set_num_threads(torch_threads)
        self.asgi = create_app(Settings.model_validate_json(settings_json))
        self.state = app_state(self.asgi)
        self.replica_id = serve.get_replica_context().replica_id.unique_id
        self.node_id = ray.get_runtime_context().get_node_id()
        self.state.metrics.replica.labels(self.replica_id, self.node_id).set(1)

    def __serve_build_asgi_app__(self) -> Any:
        # Serve runs the app's lifespan after this: the models load and warm up before the
        # replica counts as started
        return self.asgi

    def check_health(self) -> None:
        """Serve calls this every few seconds; raising marks the replica unhealthy and Serve
        replaces it."""
        state = self.state
        if not state.ready or state.pipeline is None:
            raise RuntimeError("the replica's models are not loaded")
        if state.pool is None or getattr(state.pool, "_shutdown", False):
            raise RuntimeError("the replica's worker pool has stopped")


def deployment_app(settings: Settings, options: ServeOptions) -> Any:
    """The bound Serve application (``serve.run`` takes it)."""
    import_ray()
    from ray import serve
    from ray.serve.config import BackpressureConfig

    scaling: dict[str, Any] = {"num_replicas": options.replicas}
    if options.autoscale is not None:
        lo, hi = options.autoscale
        scaling = {
            "autoscaling_config": {
                "min_replicas": lo,
                "max_replicas": hi,
                "initial_replicas": max(lo, 1),
                "target_ongoing_requests": 1,
            }
        }
    cls = serve.ingress()(_Replica)
    dep = serve.deployment(
        cls,
        name=DEPLOYMENT_NAME,
        ray_actor_options={"num_cpus": options.replica_cpus},
        max_ongoing_requests=1,
        # per router (one per proxy): the same bound the plain service puts on its queue
        max_queued_requests=max(1, settings.queue_size),
        backpressure_config=BackpressureConfig(
            status_code=503, retry_after_s=options.retry_after_s
        ),
        health_check_period_s=5,
        health_check_timeout_s=30,
        graceful_shutdown_timeout_s=settings.deadline_s,
        **scaling,
    )
    return dep.bind(settings.model_dump_json(), options.torch_threads)  # type: ignore[attr-defined]


def start(settings: Settings, options: ServeOptions) -> None:
    """Deploy on the connected cluster and return once every replica is ready."""
    import_ray()
    from ray import serve

    serve.start(
        proxy_location="HeadOnly",
        http_options={
            "host": options.host,
            "port": options.port,
            # past the app's own deadline, so that a slow frame is the app's 504, not Serve's 408
            "request_timeout_s": settings.deadline_s + 30,
        },
    )
    serve.run(deployment_app(settings, options), name=APP_NAME, route_prefix="/", blocking=False)


def proxy_answers(host: str, port: int, timeout_s: float = 5.0) -> bool:
    """Whether Serve's proxy answers at host:port (``/-/healthz``, the proxy's own route)."""
    import httpx

    target = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    try:
        return httpx.get(f"http://{target}:{port}/-/healthz", timeout=timeout_s).status_code == 200
    except httpx.HTTPError:
        return False


def port_free(host: str, port: int) -> bool:
    """Whether ``host:port`` can be bound here now (the local proxy's address)."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as sock:
        # as a server binds: a port a closed server left in TIME_WAIT is free, a listening one not
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True
