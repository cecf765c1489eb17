"""Batch replay: every frame of a folder of saved frames or a RealSense recording through the
pipeline (in-process, or a server through the SDK), one JSON line per frame.

What a long batch needs: a frame that fails is recorded as an ``error`` line and the batch goes
on; each line is written whole and flushed, after the frame's mesh files and view exist, so an
interrupt never leaves a line that looks complete without its outputs; a rerun skips the frames
already recorded (a torn last line is dropped first); nothing is ever written into the input.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..frames import FrameError, RGBDFrame
from ..results import PredictOptions, PredictResult

RESULTS_NAME = "results.jsonl"
SUMMARY_NAME = "summary.json"
CONFIG_NAME = "replay.json"
MESH_FORMATS = ("glb", "ply", "none")
STOP_POLL_S = 0.25  # how soon a stop signal that reached another thread is acted on

PredictFn = Callable[[RGBDFrame, PredictOptions], PredictResult]


class ReplayError(ValueError):
    """A replay that cannot start: bad input, output inside the input, changed options."""


@dataclass(frozen=True)
class FrameSource:
    """One input frame: its id and how to load it (loading can fail; that is the frame's error)."""

    frame_id: str
    load: Callable[[], RGBDFrame]


@dataclass
class ReplayConfig:
    """What to predict and write; how many frames run at once is how many predictors
    ``Replay`` is given."""

    classes: list[str] | None = None
    max_objects: int | None = None
    meshes: str = "glb"  # glb | ply | none: one file per object under OUT/meshes/<frame>/
    views: bool = True  # OUT/views/<frame>.html and OUT/index.html
    retry_errors: bool = False
    seed: int = 0


@dataclass
class ReplaySummary:
    frames: int = 0
    ok: int = 0
    errors: int = 0
    skipped: int = 0
    objects_per_label: dict[str, int] = field(default_factory=dict)
    failures: list[dict[str, str]] = field(default_factory=list)
    latency_s: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    frames_per_s: float = 0.0
    complete: bool = False
    interrupted: bool = False


def list_frames(input_path: str | Path) -> Iterator[FrameSource]:
    """Frame sources of INPUT: sub-folders of a folder (sorted by name), a folder that is itself
    one saved frame, or a ``.bag``/``.db3`` recording."""
    path = Path(input_path)
    if path.is_file():
        from ..clients.realsense import RECORDING_SUFFIXES, iter_recording

        if path.suffix.lower() not in RECORDING_SUFFIXES:
            raise ReplayError(f"{path}: INPUT must be a folder of saved frames, .bag or .db3")
        for frame in iter_recording(path):
            yield FrameSource(frame.frame_id, partial(_given, frame))
        return
    if not path.is_dir():
        raise ReplayError(f"INPUT not found: {path}")
    if (path / "camera.json").is_file():
        yield FrameSource(path.name, partial(RGBDFrame.load, path))
        return
    subdirs = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not subdirs:
        raise ReplayError(f"{path}: no saved frames (sub-folders with color, depth, camera.json)")
    for d in subdirs:
        yield FrameSource(d.name, partial(RGBDFrame.load, d))


def _given(frame: RGBDFrame) -> RGBDFrame:
    return frame


def read_results(path: Path) -> dict[str, dict[str, Any]]:
    """The last line per frame id of a results file; a torn last line (an interrupted write)
    is cut off the file so that appends start on a clean line."""
    if not path.is_file():
        return {}
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with path.open("r+b") as f:
            f.truncate(end)
        data = data[:end]
    out: dict[str, dict[str, Any]] = {}
    for n, raw in enumerate(data.splitlines(), 1):
        try:
            line = json.loads(raw)
            out[str(line["frame_id"])] = line
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ReplayError(
                f"{path}:{n} is not a replay result line; use another --out"
            ) from None
    return out


def _plain(text: str) -> str:
    """``text`` with every character but ASCII letters, digits, ``-``, ``_`` and ``.`` as ``_``."""
    return "".join(c if (c.isascii() and c.isalnum()) or c in "-_." else "_" for c in text)


def output_name(frame_id: str) -> str:
    """The file name (no extension) of a frame's view and mesh folder; distinct frame ids get
    distinct names, on case-insensitive file systems too. An id that is already a plain
    lower-case name of at most 100 characters is kept as it is; any other gets a plain prefix
    and ``~`` with a hash of the whole id (``a b`` -> ``a_b~…``: ``~`` is never in a kept
    name, so it cannot meet the frame really named ``a_b``)."""
    plain = _plain(frame_id)
    kept = plain == frame_id == frame_id.lower() and 0 < len(frame_id) <= 100
    if kept and not frame_id.startswith("."):
        return frame_id
    digest = hashlib.sha1(frame_id.encode("utf-8", "surrogatepass")).hexdigest()[:10]
    return f"{plain[:60].lstrip('.') or 'frame'}~{digest}"


FrameProcessor = Callable[[FrameSource], dict[str, Any]]
"""One frame's whole work (load, predict, write its files) to its result line: a
``FrameWriter`` around a predictor in this process, or a Ray actor (``warpgrasp.distributed``)."""


def error_line(frame_id: str, error: str, seconds: float = 0.0) -> dict[str, Any]:
    """The result line of a frame that failed."""
    return {
        "frame_id": frame_id,
        "status": "error",
        "error": error,
        "result": None,
        "seconds": round(seconds, 3),
    }


class FrameWriter:
    """Runs one frame and writes its mesh files and view under ``out_dir``; the result line
    it returns is written by ``Replay`` alone (in the process that owns results.jsonl)."""

    def __init__(self, out_dir: str | Path, config: ReplayConfig):
        self.out = Path(out_dir)
        self.config = config

    def options(self) -> PredictOptions:
        return PredictOptions(
            classes=self.config.classes,
            max_objects=self.config.max_objects,
            include_mesh=self.config.meshes != "none" or self.config.views,
            mesh_format="json",
            include_mask=self.config.views,
            seed=self.config.seed,
        )

    def process(self, src: FrameSource, predict: PredictFn) -> dict[str, Any]:
        t0 = time.perf_counter()
        line: dict[str, Any] = {"frame_id": src.frame_id, "status": "ok", "error": None}
        try:
            frame = src.load()
            result = predict(frame, self.options())
            result.frame_id = src.frame_id
            line["meshes"] = self._write_outputs(src.frame_id, frame, result)
            line["result"] = result.model_dump(mode="json")
        except Exception as exc:  # any failure is this frame's own; the batch goes on
            line.update(status="error", error=_describe(exc), result=None)
        line["seconds"] = round(time.perf_counter() - t0, 3)
        return line

    def _write_outputs(
        self, frame_id: str, frame: RGBDFrame, result: PredictResult
    ) -> dict[str, str]:
        """Mesh files and the view, written before the line that points at them."""
        name = output_name(frame_id)
        meshes = [o.mesh.to_trimesh() if o.mesh is not None else None for o in result.objects]
        files: dict[str, str] = {}
        if self.config.meshes != "none":
            for obj, mesh in zip(result.objects, meshes, strict=True):
                if mesh is None:
                    continue
                rel = f"meshes/{name}/{obj.id:03d}_{_plain(obj.label)}.{self.config.meshes}"
                dest = self.out / rel
                dest.parent.mkdir(parents=True, exist_ok=True)
                tmp = dest.with_name(dest.name + ".partial")
                tmp.write_bytes(mesh.export(file_type=self.config.meshes))
                tmp.replace(dest)
                files[str(obj.id)] = rel
        if self.config.views:
            from ..viewer import write_thumbnail, write_view

            write_view(
                frame, result, self.out / "views" / f"{name}.html", "../plotly.min.js", meshes
            )
            write_thumbnail(frame, result, self.out / "views" / f"{name}.jpg")
        for obj in result.objects:  # the line keeps the numbers; geometry lives in the files
            obj.mesh = None
            obj.mask = None
        return files


class Replay:
    """One replay into ``out_dir``; ``run`` processes what is not recorded yet, as many frames
    at once as it has predictors (or ``processors``, which replace them)."""

    def __init__(
        self,
        input_path: str | Path,
        out_dir: str | Path,
        predict_fns: list[PredictFn],
        config: ReplayConfig | None = None,
        source: str = "in-process",
        processors: list[FrameProcessor] | None = None,
    ):
        self.input = Path(input_path)
        self.out = Path(out_dir)
        self.config = config or ReplayConfig()
        if self.config.meshes not in MESH_FORMATS:
            raise ReplayError(f"--meshes must be one of {MESH_FORMATS}, got {self.config.meshes!r}")
        writer = FrameWriter(self.out, self.config)
        self.processors = processors or [partial(writer.process, predict=fn) for fn in predict_fns]
        if not self.processors:
            raise ReplayError("at least one predictor is needed")
        self.source = source
        inp, out = self.input.resolve(), self.out.resolve()
        if out == inp or inp in out.parents or (inp.is_file() and out == inp.parent):
            raise ReplayError(
                f"--out {self.out} is inside INPUT {self.input}: replay never writes there"
            )
        self.results_path = self.out / RESULTS_NAME

    # --- bookkeeping ------------------------------------------------------------------------
    def _check_config(self) -> None:
        """Refuse to mix results of different options in one results file."""
        want = {
            "input": str(self.input.resolve()),
            "classes": self.config.classes,
            "max_objects": self.config.max_objects,
            "meshes": self.config.meshes,
            "seed": self.config.seed,
        }
        path = self.out / CONFIG_NAME
        if path.is_file():
            have = json.loads(path.read_text())
            diff = sorted(k for k in want if have.get(k) != want[k])
            if diff:
                raise ReplayError(
                    f"{self.out} holds a replay with other {', '.join(diff)} "
                    f"({ {k: have.get(k) for k in diff} }); use another --out or remove it"
                )
        else:
            self.out.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".partial")
            tmp.write_text(json.dumps(want, indent=1))
            tmp.replace(path)

    # --- the batch --------------------------------------------------------------------------
    def run(
        self, progress: Callable[[int, int | None, ReplaySummary], None] | None = None
    ) -> ReplaySummary:
        """Process every frame not recorded yet; ``progress(done, total, summary)`` after each
        (total is None for a recording, which is counted as it plays)."""
        self._check_config()
        if self.config.views:
            from ..viewer import write_plotly_js

            write_plotly_js(self.out)
        done = read_results(self.results_path)
        summary = ReplaySummary()
        sources: Iterator[FrameSource] = list_frames(self.input)
        total = None
        if self.input.is_dir():  # cheap to count up front
            listed = list(sources)
            total, sources = len(listed), iter(listed)
        # Ctrl-C and SIGTERM stop the run. The handler records the signal before it raises:
        # a KeyboardInterrupt raised while the main thread runs someone else's code (a
        # finaliser, a callback that catches it) is lost, and a signal that lands on another
        # thread reaches the main one only when it next runs Python, so the loop also checks
        # the record, at least every STOP_POLL_S.
        stops: list[int] = []

        def on_stop(signum: int, frame: Any) -> None:
            stops.append(signum)
            raise KeyboardInterrupt(f"signal {signum}")

        stop_signals = (signal.SIGINT, signal.SIGTERM)
        previous = {sig: signal.getsignal(sig) for sig in stop_signals} if _main_thread() else {}
        for sig in previous:
            signal.signal(sig, on_stop)
        free = list(self.processors)
        busy: dict[Future[dict[str, Any]], FrameProcessor] = {}
        pool = ThreadPoolExecutor(max_workers=len(free), thread_name_prefix="replay")
        results = self.results_path.open("a", encoding="utf-8")
        t0 = time.perf_counter()

        def finish_some(stops_seen: int) -> None:
            """Record the frames that finish next; raise KeyboardInterrupt if more stop
            signals than ``stops_seen`` have come meanwhile."""
            finished: set[Future[dict[str, Any]]] = set()
            while not finished:
                if len(stops) > stops_seen:
                    raise KeyboardInterrupt(f"signal {stops[-1]}")
                finished, _ = wait(busy, timeout=STOP_POLL_S, return_when=FIRST_COMPLETED)
            for fut in finished:
                free.append(busy.pop(fut))
                line = fut.result()
                results.write(json.dumps(line) + "\n")  # one whole line, then on disk
                results.flush()
                os.fsync(results.fileno())
                done[line["frame_id"]] = line
                _count(summary, line)
                if progress is not None:
                    progress(summary.frames + summary.skipped, total, summary)

        try:
            for src in sources:
                prev = done.get(src.frame_id)
                if prev is not None and not (
                    self.config.retry_errors and prev.get("status") == "error"
                ):
                    summary.skipped += 1
                    if progress is not None:
                        progress(summary.frames + summary.skipped, total, summary)
                    continue
                while not free:
                    finish_some(0)
                if stops:  # its KeyboardInterrupt was lost
                    raise KeyboardInterrupt(f"signal {stops[-1]}")
                fn = free.pop()
                busy[pool.submit(fn, src)] = fn
            while busy:
                finish_some(0)
            summary.complete = True
        except KeyboardInterrupt:
            # Stop taking frames; those in flight finish and are written. A second interrupt
            # abandons them: they are not recorded, so the next run simply redoes them.
            summary.interrupted = True
            seen = len(stops)
            try:
                while busy:
                    finish_some(seen)
            except KeyboardInterrupt:
                pass
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
            results.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            summary.wall_s = round(time.perf_counter() - t0, 3)
            self._write_summary(summary, done)
        return summary

    def _write_summary(self, summary: ReplaySummary, done: dict[str, dict[str, Any]]) -> None:
        """summary.json over every recorded frame (this run and earlier ones); ``complete`` is
        false after an interrupt."""
        lines = list(done.values())
        ok = [ln for ln in lines if ln.get("status") == "ok"]
        labels: Counter[str] = Counter(
            o["label"] for ln in ok for o in (ln.get("result") or {}).get("objects", [])
        )
        secs = np.array([ln["seconds"] for ln in ok], dtype=float)
        out: dict[str, Any] = {
            "input": str(self.input),
            "source": self.source,
            "frames": len(lines),
            "ok": len(ok),
            "errors": len(lines) - len(ok),
            "objects": int(sum(labels.values())),
            "objects_per_label": dict(sorted(labels.items())),
            "failures": [
                {"frame_id": ln["frame_id"], "error": ln.get("error")}
                for ln in lines
                if ln.get("status") != "ok"
            ],
            "latency_s": _percentiles(secs),
            "this_run": {
                "processed": summary.frames,
                "skipped": summary.skipped,
                "wall_s": summary.wall_s,
                "frames_per_s": round(summary.frames / summary.wall_s, 3)
                if summary.wall_s > 0
                else 0.0,
            },
            "complete": summary.complete,
            "interrupted": summary.interrupted,
        }
        summary.objects_per_label = out["objects_per_label"]
        summary.latency_s = out["latency_s"]
        summary.frames_per_s = out["this_run"]["frames_per_s"]
        tmp = self.out / (SUMMARY_NAME + ".partial")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(self.out / SUMMARY_NAME)
        if self.config.views:
            from ..viewer import write_index

            entries = []
            for ln in lines:
                name = output_name(ln["frame_id"])
                entries.append(
                    {
                        "frame_id": ln["frame_id"],
                        "status": ln.get("status"),
                        "error": ln.get("error"),
                        "view": f"views/{name}.html",
                        "thumbnail": f"views/{name}.jpg",
                        "objects": len((ln.get("result") or {}).get("objects", [])),
                    }
                )
            write_index(self.out, entries)


def _count(summary: ReplaySummary, line: dict[str, Any]) -> None:
    summary.frames += 1
    if line["status"] == "ok":
        summary.ok += 1
    else:
        summary.errors += 1
        summary.failures.append({"frame_id": line["frame_id"], "error": line["error"]})


def _percentiles(secs: np.ndarray) -> dict[str, float]:
    if secs.size == 0:
        return {}
    p50, p90, p99 = np.percentile(secs, [50, 90, 99])
    return {
        "p50": round(float(p50), 3),
        "p90": round(float(p90), 3),
        "p99": round(float(p99), 3),
        "max": round(float(secs.max()), 3),
        "mean": round(float(secs.mean()), 3),
    }


def _describe(exc: BaseException) -> str:
    if isinstance(exc, FrameError):
        return str(exc)
    from ..clients.sdk import WarpgraspError

    if isinstance(exc, WarpgraspError):
        return str(exc)
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()
