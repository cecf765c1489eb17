"""``warpgrasp replay --ray``: frames mapped over a pool of Ray actors, each holding one
pipeline and writing its frames' meshes and views into OUT itself (shared storage on a
cluster), while this process keeps the replay's contract: one ``results.jsonl`` line per
frame written only after its files exist, resume, a failing frame recorded and the batch
going on, Ctrl-C finishing the frames in flight.

Why actors and not Ray Data: that contract lives in ``Replay``'s loop, which needs each frame's
line back as soon as it is done, and a bound on the frames in flight (one per actor). Ray
Data's streaming executor would sit between the two with its own buffering and retries, and
on a small machine its actor pool starves its own read tasks (FACTS.md); a task per frame would
build a pipeline per frame (models load in about 2 s)."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..pipelines.replay import FrameProcessor, FrameSource, ReplayConfig, error_line
from ..settings import Settings
from .cluster import import_ray

# a frame that takes longer than this on a worker is recorded as failed and the batch goes on
FRAME_TIMEOUT_S = 600.0


class FrameWorker:
    """A Ray actor: the pipeline, built on the actor's own thread (the one that runs its
    frames), and the writer of OUT's files."""

    def __init__(self, settings_json: str, out_dir: str, config: dict[str, Any], threads: int):
        import torch

        from ..pipelines.factory import load_pipeline
        from ..pipelines.replay import FrameWriter

        torch.set_num_threads(threads)
        settings = Settings.model_validate_json(settings_json)
        _, self.pipeline = load_pipeline(settings)
        self.writer = FrameWriter(Path(out_dir), ReplayConfig(**config))

    def process(self, src: FrameSource) -> dict[str, Any]:
        return self.writer.process(src, self.pipeline.predict)

    def ready(self) -> bool:
        return True


def start_workers(
    settings: Settings,
    out_dir: Path,
    config: ReplayConfig,
    workers: int,
    worker_cpus: float = 1.0,
    start_timeout_s: float = 300.0,
) -> tuple[list[FrameProcessor], list[Any]]:
    """``workers`` actors on the connected cluster, started and loaded (bounded wait), and a
    processor per actor for ``Replay``; returns (processors, actors)."""
    ray = import_ray()
    from ray.exceptions import GetTimeoutError, RayActorError

    actor_cls = ray.remote(
        num_cpus=worker_cpus,
        # an actor that dies (its node lost, killed for memory) is started again for the next
        # frame; the frame it was running is recorded as failed, not run twice
        max_restarts=3,
        max_task_retries=0,
    )(FrameWorker)
    threads = max(1, int(worker_cpus))
    actors = [
        actor_cls.remote(settings.model_dump_json(), str(out_dir), asdict(config), threads)
        for _ in range(workers)
    ]
    try:
        ray.get([a.ready.remote() for a in actors], timeout=start_timeout_s)
    except GetTimeoutError:
        for a in actors:
            ray.kill(a)
        raise TimeoutError(
            f"{workers} replay workers of {worker_cpus:g} CPU did not start within "
            f"{start_timeout_s:.0f} s: does the cluster have {workers * worker_cpus:g} free CPUs?"
        ) from None

    def processor(actor: Any) -> FrameProcessor:
        def run(src: FrameSource) -> dict[str, Any]:
            t0 = time.perf_counter()
            ref = actor.process.remote(src)
            try:
                return dict(ray.get(ref, timeout=FRAME_TIMEOUT_S))
            except GetTimeoutError:
                # a running actor task cannot be interrupted: the actor is restarted instead
                # (max_restarts), so the next frame does not queue behind this one
                ray.kill(actor, no_restart=False)
                return error_line(
                    src.frame_id,
                    f"the frame took longer than {FRAME_TIMEOUT_S:.0f} s on its Ray worker",
                    time.perf_counter() - t0,
                )
            except RayActorError as exc:
                return error_line(
                    src.frame_id,
                    f"its Ray worker died while running it ({type(exc).__name__}); "
                    "rerun with --retry-errors",
                    time.perf_counter() - t0,
                )

        return run

    return [processor(a) for a in actors], actors
