"""The ``warpgrasp`` command (ARCHITECTURE.md "Command line")."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


class CLIError(Exception):
    """A user error: printed as ``warpgrasp: error: ...`` with exit code 2, no traceback."""


def _parse_vector(text: str, name: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise CLIError(f"{name} must be three comma-separated numbers, got {text!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise CLIError(f"{name} must be a non-zero 3-vector like 0,0,1, got {text!r}")
    return v


def load_cloud(path: Path) -> np.ndarray:
    """An (N, 3) cloud in metres from ``.npy``, or the first array of an ``.npz``."""
    if not path.is_file():
        raise CLIError(f"cloud file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.lib.npyio.NpzFile):
            with data:
                if not data.files:
                    raise CLIError(f"{path}: the .npz holds no arrays")
                data = data[data.files[0]]
    except (ValueError, OSError, EOFError) as exc:
        raise CLIError(f"{path}: not a readable .npy/.npz cloud ({exc})") from exc
    arr = np.asarray(data)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.number):
        raise CLIError(
            f"{path}: expected an (N, 3) numeric array in metres, got shape {arr.shape} {arr.dtype}"
        )
    return arr.astype(np.float64)


def cmd_fit(args: argparse.Namespace) -> int:
    from .models.shape.inference import FitConfig, Mode, ShapeFitter
    from .models.shape.model import ShapeModelError
    from .models.zoo import load_model
    from .pipelines.shape import object_result

    cloud = load_cloud(Path(args.cloud))
    try:
        model = load_model(args.cls)
    except ShapeModelError as exc:
        raise CLIError(str(exc)) from None
    up = _parse_vector(args.up, "--up") if args.up else None
    mode: Mode = args.mode or ("upright" if up is not None else "so3")
    if mode == "upright" and up is None:
        raise CLIError(
            "--mode upright needs --up X,Y,Z (the support-plane normal in the cloud's frame)"
        )
    try:
        fit = ShapeFitter(model, FitConfig(mode=mode, seed=args.seed)).fit(cloud, up)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    result = object_result(fit, label=model.category, num_points=len(cloud))
    text = result.model_dump_json(indent=None if args.compact else 1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    else:
        print(text)
    return 0


def cmd_learn(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .models.shape.learning import LearnConfig, learn_shape_model, load_meshes

    try:
        meshes, paths = load_meshes(args.mesh_dir, centre=args.centre)
    except (FileNotFoundError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    if args.up.lower() not in ("z", "0,0,1"):
        from .models.shape.rotations import align_vectors

        up = {"x": "1,0,0", "y": "0,1,0"}.get(args.up.lower(), args.up)
        rot = np.eye(4)
        rot[:3, :3] = align_vectors(_parse_vector(up, "--up"), np.array([0.0, 0.0, 1.0]))
        for m in meshes:
            m.apply_transform(rot)  # store every model z up
    config = LearnConfig(
        num_components=args.components,
        alpha=args.alpha,
        beta=args.beta,
        canonical=args.canonical,
        seed=args.seed,
    )
    bars: dict[str, tqdm] = {}

    def progress(done: int, total: int, stage: str) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="run", file=sys.stderr)
        bar.update(done - bar.n)

    try:
        model = learn_shape_model(meshes, args.cls, config, paths, progress=progress)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    finally:
        for bar in bars.values():
            bar.close()
    model.metadata["round_section"] = bool(args.round)
    out = model.save(args.out)
    print(
        f"wrote {out}: {model.num_points} points ({model.num_vertices} vertices), "
        f"{model.num_components} components, canonical #{model.metadata['canonical_index']} "
        f"({paths[model.metadata['canonical_index']].name}), {model.metadata['learn_seconds']} s"
    )
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    from .models.zoo import ZOO_DIR, available, load_model

    rows = []
    for name in available():
        m = load_model(name)
        ext = m.canonical_points.max(0) - m.canonical_points.min(0)
        rows.append(
            {
                "name": name,
                "points": m.num_points,
                "vertices": m.num_vertices,
                "components": m.num_components,
                "canonical_extent_m": [round(float(e), 3) for e in ext],
                "path": str(ZOO_DIR / f"{name}.npz"),
            }
        )
    if args.json:
        print(json.dumps({"shape_models": rows}, indent=1))
    else:
        print("Category shape models:")
        for r in rows:
            print(
                f"  {r['name']:<8} {r['points']:>6} points, {r['vertices']:>5} vertices, "
                f"{r['components']} components, extent {r['canonical_extent_m']} m"
            )
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from .frames import FrameError, RGBDFrame
    from .pipelines.factory import load_pipeline
    from .results import PredictOptions
    from .settings import Settings, SettingsError

    try:
        frame = RGBDFrame.load(args.frame_dir)
        settings = Settings.from_env()
    except (FrameError, SettingsError) as exc:
        raise CLIError(str(exc)) from None
    classes = _class_list(args.classes)
    _, pipeline = load_pipeline(settings)
    result = pipeline.predict(
        frame,
        PredictOptions(classes=classes, max_objects=args.max_objects, include_mask=args.masks),
    )
    text = result.model_dump_json(indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
        labels = ", ".join(f"{o.label} ({len(o.grasps)} grasps)" for o in result.objects)
        print(
            f"{len(result.objects)} objects in {result.timings_ms['total_ms'] / 1000:.1f} s: {labels}"
        )
    else:
        print(text)
    return 0


def cmd_place(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .frames import FrameError, RGBDFrame
    from .pipelines.factory import load_pipeline
    from .pipelines.placement import PlacementError
    from .results import PlaceRequest
    from .settings import Settings, SettingsError

    try:
        frame = RGBDFrame.load(args.frame_dir)
        settings = Settings.from_env()
        request = PlaceRequest(
            child=args.child, parent=args.parent, child_id=args.child_id, parent_id=args.parent_id,
            demonstration=args.demonstration, refine=not args.no_refine,
        )  # fmt: skip
    except (FrameError, SettingsError) as exc:
        raise CLIError(str(exc)) from None
    except ValidationError as exc:
        err = exc.errors()[0]
        raise CLIError(
            f"--{'-'.join(map(str, err['loc'])).replace('_', '-')}: {err['msg']}"
        ) from None
    from .pipelines.place_demonstrations import placement_store

    _, pipeline = load_pipeline(settings)
    # the user's placement demonstrations too, as the service chooses from them
    pipeline.set_user_placements(placement_store(settings.demonstrations_dir).list())
    try:
        result = pipeline.place(frame, request)
    except PlacementError as exc:
        raise CLIError(f"--{exc.field.replace('_', '-')}: {str(exc).split(': ', 1)[1]}") from None
    text = result.model_dump_json(indent=1)
    if args.html:
        from .viewer import render_place_html

        Path(args.html).write_text(
            render_place_html(frame, result, gripper=pipeline.grasps.gripper)
        )
        print(f"wrote {args.html}", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(text + "\n")
        grasp = result.grasp.source if result.grasp else f"no grasp ({result.no_grasp_reason})"
        print(
            f"{result.child.label} {result.child.id} on {result.parent.label} {result.parent.id} by "
            f"{result.demonstration}: score {result.score:.2f}, grasp {grasp}, "
            f"{result.timings_ms['total_ms'] / 1000:.1f} s"
        )
    else:
        print(text)
    return 0


def _demonstrations_dir(args: argparse.Namespace) -> Path:
    """``--dir``, else the settings' demonstrations folder."""
    from .settings import Settings, SettingsError

    try:
        return Path(args.dir or Settings.from_env().demonstrations_dir)
    except SettingsError as exc:
        raise CLIError(str(exc)) from None


def _remove(store, name: str, what: str) -> int:  # type: ignore[no-untyped-def]
    """``demo rm`` and ``place-demo rm``: remove a file of ``store``, or say why not."""
    try:
        if not store.delete(name):
            raise CLIError(f"no {what} named {name!r} in {store.folder}")
    except ValueError as exc:  # the store's error for a name it cannot hold
        raise CLIError(str(exc)) from None
    print(f"removed {name}")
    return 0


def _numbers(text: str | None, count: int, option: str, kind: type) -> tuple | None:
    """``x,y[,z]`` from the command line, or None."""
    if text is None:
        return None
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise CLIError(f"{option} takes {count} comma-separated numbers, got {text!r}")
    return values


def cmd_place_demo(args: argparse.Namespace) -> int:
    from .models.placing.demonstration import PlaceDemonstrationError
    from .pipelines.place_demonstrations import placement_store
    from .pipelines.placement import bundled_placements

    store = placement_store(_demonstrations_dir(args))
    if args.place_demo_command == "list":
        for d in bundled_placements() + store.list():
            err = d.metadata.get("self_error_mm")
            print(
                f"{d.name:<24} {d.child:>8} on {d.parent:<9} {d.num_points:>3} points, "
                f"{d.metadata.get('source', 'bundled')}"
                + ("" if err is None else f", self-error {err} mm")
            )
        return 0
    if args.place_demo_command == "rm":
        if any(d.name == args.name for d in bundled_placements()):
            raise CLIError(f"{args.name!r} is a bundled placement demonstration")
        return _remove(store, args.name, "placement demonstration")
    from .frames import FrameError, RGBDFrame, parse_pose
    from .pipelines.factory import load_pipeline
    from .pipelines.place_demonstrations import record_place_demonstration
    from .pipelines.placement import PlacementError
    from .settings import Settings, SettingsError

    try:
        store.check_name(args.name)
    except PlaceDemonstrationError as exc:
        raise CLIError(f"--name: {exc}") from None
    if any(d.name == args.name for d in bundled_placements() + store.list()):
        raise CLIError(f"a placement demonstration {args.name!r} exists; remove it first")
    child_px = _numbers(args.child_pixel, 2, "--child-pixel", int)
    parent_px = _numbers(args.parent_pixel, 2, "--parent-pixel", int)
    pre = _numbers(args.pre_place, 3, "--pre-place", float)
    try:
        frame = RGBDFrame.load(args.frame_dir)
        motion = (
            None
            if args.motion is None
            else parse_pose(json.loads(Path(args.motion).read_text()), "--motion")
        )
    except FrameError as exc:
        raise CLIError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise CLIError(
            f"--motion: need a JSON file holding a 4x4 matrix or a pose object ({exc})"
        ) from None
    try:  # the pipeline POST /v1/place-demonstrations runs, from the same settings
        _, pipeline = load_pipeline(Settings.from_env())
    except SettingsError as exc:
        raise CLIError(str(exc)) from None
    try:
        demo = record_place_demonstration(
            pipeline, frame, args.child, args.parent, args.name, child_px, parent_px,  # type: ignore[arg-type]
            motion, pre, args.world,
        )  # fmt: skip
    except PlacementError as exc:
        raise CLIError(f"--{exc.field.replace('_', '-')}: {str(exc).split(': ', 1)[1]}") from None
    path = store.save(demo)
    print(
        f"wrote {path}: {demo.child} on {demo.parent}, {demo.num_points} points, "
        f"self-error {demo.metadata['self_error_mm']} mm"
    )
    if "warning" in demo.metadata:
        print(f"warning: {demo.metadata['warning']}", file=sys.stderr)
    return 0


def _demo_store(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from .pipelines.demonstrations import DemonstrationStore

    return DemonstrationStore(_demonstrations_dir(args))


def cmd_demo(args: argparse.Namespace) -> int:
    from .models.grasping.demonstration import DemonstrationError

    store = _demo_store(args)
    if args.demo_command == "list":
        for d in store.list():
            print(
                f"{d.name:<24} {d.category:<8} {d.gripper:<14} width {d.width_m * 1000:.0f} mm, "
                f"self-error {d.metadata.get('self_error_mm', '?')} mm"
            )
        return 0
    if args.demo_command == "rm":
        return _remove(store, args.name, "demonstration")
    from .frames import FrameError, RGBDFrame, parse_pose
    from .pipelines.demonstrations import record_demonstration

    try:
        frame = RGBDFrame.load(args.frame_dir)
        pose = parse_pose(json.loads(Path(args.gripper_pose).read_text()), "--gripper-pose")
    except FrameError as exc:
        raise CLIError(str(exc)) from None
    except (OSError, ValueError) as exc:
        raise CLIError(
            f"--gripper-pose: need a JSON file holding a 4x4 matrix or a pose object ({exc})"
        ) from None
    box = tuple(float(v) for v in args.box.split(",")) if args.box else None
    pixel = tuple(int(v) for v in args.pixel.split(",")) if args.pixel else None
    if box is not None and len(box) != 4:
        raise CLIError("--box takes x0,y0,x1,y1")
    if pixel is not None and len(pixel) != 2:
        raise CLIError("--pixel takes x,y")
    if any(d.name == args.name for d in store.list()):
        raise CLIError(f"a demonstration {args.name!r} exists in {store.folder}; remove it first")
    from .pipelines.factory import load_pipeline
    from .settings import Settings, SettingsError

    try:  # the pipeline /predict and POST /v1/demonstrations run, from the same settings
        _, pipeline = load_pipeline(Settings.from_env())
    except SettingsError as exc:
        raise CLIError(str(exc)) from None
    try:
        demo = record_demonstration(
            pipeline,
            frame,
            args.cls,
            pose,
            args.name,
            box,
            pixel,  # type: ignore[arg-type]
            args.gripper,
            args.world,
        )
    except DemonstrationError as exc:
        raise CLIError(str(exc)) from None
    path = store.save(demo)
    print(
        f"wrote {path}: {demo.category}, {len(demo.canonical_indices)} held points, "
        f"width {demo.width_m * 1000:.0f} mm, self-error "
        + (
            "unknown (a second fit of the object could not carry it)"
            if demo.metadata["self_error_mm"] is None
            else f"{demo.metadata['self_error_mm']} mm"
        )
    )
    return 0


def _class_list(text: str | None) -> list[str] | None:
    return [c.strip() for c in text.split(",") if c.strip()] if text else None


def _ray_replay_workers(args: argparse.Namespace, settings: Any, config: Any) -> tuple[Any, str]:
    """Replay's processors as Ray actors on the cluster ``--ray`` names (a local one when it
    names none). Paths go to the workers absolute: they may run in another folder or node."""
    from .distributed.cluster import connect, import_ray
    from .distributed.replay import start_workers
    from .models.detectors.base import MissingBackendError

    address = None if args.ray == "local" else args.ray
    try:
        # shut down at the end only a connection this command made
        args.ray_owned = not import_ray().is_initialized()
        connect(address)
        processors, args.ray_actors = start_workers(
            settings, Path(args.out).resolve(), config, args.workers, args.worker_cpus
        )
    except (MissingBackendError, TimeoutError) as exc:
        raise CLIError(str(exc)) from None
    args.input = str(Path(args.input).resolve())
    return processors, f"ray {address or 'local'} ({args.workers} workers)"


def _per_thread_predictor(settings: Any, workers: int) -> Any:
    """A predict function that runs each replay thread's own pipeline, built on that thread the
    first time it runs a frame: a pipeline built on one thread and run on another ran every
    frame slower (measured on 8 rendered frames, one worker: 0.47 frames/s built on the main
    thread, 0.85 built on the worker). The models load once, here; a missing backend fails
    here too."""
    import os
    import threading

    import torch

    from .models.detectors.base import MissingBackendError
    from .pipelines.factory import build_pipeline, bundled_models, check_backends

    try:
        check_backends(settings)
    except MissingBackendError as exc:
        raise CLIError(str(exc)) from None
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))
    models, device = bundled_models(), settings.resolved_device()
    local = threading.local()

    def predict(frame, options):  # type: ignore[no-untyped-def]
        pipeline = getattr(local, "pipeline", None)
        if pipeline is None:
            pipeline = local.pipeline = build_pipeline(settings, models, device)
        return pipeline.predict(frame, options)

    return predict


def cmd_replay(args: argparse.Namespace) -> int:
    import os

    from tqdm import tqdm

    from .pipelines.replay import Replay, ReplayConfig, ReplayError, ReplaySummary

    if args.workers < 1:
        raise CLIError("--workers must be at least 1")
    config = ReplayConfig(
        classes=_class_list(args.classes),
        max_objects=args.max_objects,
        meshes=args.meshes,
        views=not args.no_views,
        retry_errors=args.retry_errors,
        seed=args.seed,
    )
    processors = None
    if args.server and args.ray:
        raise CLIError("--server and --ray: choose one")
    if args.server:
        from .clients.sdk import Client

        client = Client(
            args.server, api_key=args.api_key or os.environ.get("WARPGRASP_API_KEY"), timeout=600
        )

        def remote(frame, opts):  # type: ignore[no-untyped-def]
            return client.predict(frame, **opts.model_dump(exclude_none=True))

        fns, source = [remote] * args.workers, f"server {args.server}"
    else:
        from .settings import Settings, SettingsError

        try:
            settings = Settings.from_env()
        except SettingsError as exc:
            raise CLIError(str(exc)) from None
        if args.ray:
            processors, source = _ray_replay_workers(args, settings, config)
            fns = []
        else:
            fns = [_per_thread_predictor(settings, args.workers)] * args.workers
            source = "in-process"
    bar = tqdm(unit="frame", file=sys.stderr, dynamic_ncols=True)

    def progress(n: int, total: int | None, summary: ReplaySummary) -> None:
        if total is not None and bar.total != total:
            bar.total = total
        bar.set_postfix(ok=summary.ok, errors=summary.errors, skipped=summary.skipped)
        bar.update(n - bar.n)

    try:
        summary = Replay(args.input, args.out, fns, config, source, processors).run(progress)
    except ReplayError as exc:
        raise CLIError(str(exc)) from None
    finally:
        bar.close()
        if args.ray:  # the workers go now, whoever owns the cluster
            import ray

            for actor in getattr(args, "ray_actors", []):
                ray.kill(actor)
            if getattr(args, "ray_owned", False):
                ray.shutdown()
    state = "interrupted" if summary.interrupted else "done"
    print(
        f"{state}: {summary.frames} frames processed ({summary.ok} ok, {summary.errors} errors), "
        f"{summary.skipped} already recorded; {sum(summary.objects_per_label.values())} objects "
        f"in all; results in {Path(args.out) / 'results.jsonl'}"
    )
    for f in summary.failures[:10]:
        print(f"  failed {f['frame_id']}: {f['error']}", file=sys.stderr)
    if summary.interrupted:
        print("interrupted: run the same command again to resume", file=sys.stderr)
        return 130
    return 1 if summary.errors else 0


def cmd_record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .clients.realsense import RealSenseError, record

    bar = tqdm(total=args.count, unit="frame", file=sys.stderr)
    try:
        saved = record(
            args.out,
            args.count,
            args.bag,
            width=args.width,
            height=args.height,
            fps=args.fps,
            every=args.every,
            serial=args.serial,
            progress=lambda n, total: bar.update(n - bar.n),
        )
    except RealSenseError as exc:
        raise CLIError(str(exc)) from None
    finally:
        bar.close()
    print(
        f"saved {len(saved)} frames in {args.out}" + (f", recording {args.bag}" if args.bag else "")
    )
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .frames import FrameError, RGBDFrame
    from .results import PredictResult
    from .viewer import write_view

    try:
        data = json.loads(Path(args.result).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CLIError(f"{args.result}: not a readable result JSON ({exc})") from None
    if isinstance(data, dict) and "result" in data and "status" in data:  # a replay line
        if data["status"] != "ok":
            raise CLIError(
                f"{args.result}: frame {data.get('frame_id')} failed: {data.get('error')}"
            )
        data = data["result"]
    try:
        result = PredictResult.model_validate(data)
        frame = RGBDFrame.load(args.frame)
    except ValidationError as exc:
        raise CLIError(
            f"{args.result}: not a warpgrasp result ({exc.errors()[0]['msg']})"
        ) from None
    except FrameError as exc:
        raise CLIError(str(exc)) from None
    out = write_view(frame, result, args.out)
    print(
        f"wrote {out}"
        + (
            ""
            if any(o.mask for o in result.objects)
            else " (no masks in the result: boxes only; predict with --masks)"
        )
    )
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from .models.detectors.base import MissingBackendError
    from .pipelines.factory import check_backends
    from .service.app import create_app
    from .service.settings import Settings, SettingsError

    try:
        settings = Settings.from_env()
        check_backends(settings)
    except (SettingsError, MissingBackendError) as exc:
        raise CLIError(str(exc)) from None
    if args.ray:
        return _serve_on_ray(args, settings)
    given = [
        f
        for f in ("address", "replicas", "autoscale", "replica_cpus")
        if getattr(args, f) is not None
    ]
    if given:
        raise CLIError(f"--{given[0].replace('_', '-')} needs --ray")
    uvicorn.run(
        create_app(settings),
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        timeout_graceful_shutdown=30,
    )
    return 0


def _serve_on_ray(args: argparse.Namespace, settings: Any) -> int:
    """The same app as Ray Serve replicas, until Ctrl-C or SIGTERM (which remove the app; a
    local cluster this command started goes with it)."""
    import signal
    import threading

    from .distributed import serving
    from .distributed.cluster import connect
    from .models.detectors.base import MissingBackendError

    try:
        options = serving.ServeOptions(
            replicas=1 if args.replicas is None else args.replicas,
            autoscale=serving.parse_autoscale(args.autoscale) if args.autoscale else None,
            replica_cpus=1.0 if args.replica_cpus is None else args.replica_cpus,
            host=args.host,
            port=args.port,
        )
        if args.address is None and not serving.port_free(args.host, args.port):
            # the local proxy would fail to bind after Ray had started (a traceback, 10 s on)
            raise CLIError(f"--port {args.port}: {args.host}:{args.port} is already in use")
        ray = connect(args.address)
    except (ValueError, MissingBackendError) as exc:
        raise CLIError(str(exc)) from None
    from ray import serve

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        try:
            serving.start(settings, options)
        except Exception as exc:  # Ray's errors wrap the cause in pages of remote traceback
            cause = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
            raise CLIError(f"Ray Serve did not start: {cause}") from None
        shape = (
            f"autoscaling {options.autoscale[0]}-{options.autoscale[1]} replicas"
            if options.autoscale
            else f"{options.replicas} replica{'s' * (options.replicas > 1)}"
        )
        print(
            f"warpgrasp on Ray Serve: http://{args.host}:{args.port} ({shape}, "
            f"{options.replica_cpus:g} CPU each); Ctrl-C stops",
            file=sys.stderr,
            flush=True,
        )
        if not serving.proxy_answers(args.host, args.port):
            print(
                f"warpgrasp: warning: nothing answers at {args.host}:{args.port}: Serve already "
                "ran on this cluster with other HTTP options (they are the first Serve's), or "
                "the proxy is on another machine (the head)",
                file=sys.stderr,
                flush=True,
            )
        stop.wait()
    finally:
        try:
            serve.delete(serving.APP_NAME)
            if args.address is None:
                serve.shutdown()
        finally:
            ray.shutdown()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="warpgrasp", description="Grasp perception by shape and interaction warping."
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the HTTP service on the embedded default")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--log-level", default="info")
    s.add_argument(
        "--ray", action="store_true", help="serve as Ray Serve replicas (warpgrasp[ray])"
    )
    s.add_argument(
        "--address",
        help="with --ray: the cluster to join (auto, or ray://HOST:10001); default: a local one",
    )
    scale = s.add_mutually_exclusive_group()
    scale.add_argument("--replicas", type=int, help="with --ray: how many replicas (default 1)")
    scale.add_argument("--autoscale", metavar="MIN:MAX", help="with --ray: replicas by load")
    s.add_argument(
        "--replica-cpus", type=float, help="with --ray: CPUs (and torch threads) each (default 1)"
    )
    s.set_defaults(func=cmd_serve)

    pr = sub.add_parser(
        "predict", help="objects, meshes, poses and grasps in one saved frame (no server)"
    )
    pr.add_argument("frame_dir")
    pr.add_argument("--json", help="write the result here (else print it)")
    pr.add_argument("--classes", help="comma-separated names to look for, e.g. mug,bowl")
    pr.add_argument("--max-objects", type=int, default=None)
    pr.add_argument("--masks", action="store_true", help="include COCO RLE masks")
    pr.set_defaults(func=cmd_predict)

    pl = sub.add_parser(
        "place", help="where a child object goes on a parent in one saved frame (no server)"
    )
    pl.add_argument("frame_dir")
    pl.add_argument("--child", required=True, help="the object to move: mug, bowl, bottle")
    pl.add_argument("--parent", required=True, help="what it goes on: mug_tree, mug, open_box")
    pl.add_argument("--child-id", type=int, help="this object of the frame is the child")
    pl.add_argument("--parent-id", type=int, help="this object of the frame is the parent")
    pl.add_argument("--demonstration", help="a placement demonstration by name")
    pl.add_argument("--no-refine", action="store_true", help="the transfer alone, no overlap fix")
    pl.add_argument("--json", help="write the result here (else print it)")
    pl.add_argument(
        "--html", help="also write the placement as a page: both objects, where the child goes, "
        "the gripper at the placement"
    )  # fmt: skip
    pl.set_defaults(func=cmd_place)

    f = sub.add_parser(
        "fit", help="fit a category model to one segmented cloud (N x 3 .npy, metres)"
    )
    f.add_argument("cloud")
    f.add_argument("--class", dest="cls", required=True, help="bundled category or model .npz path")
    f.add_argument("--up", help="support-plane normal in the cloud's frame, e.g. 0,0,1")
    f.add_argument(
        "--mode",
        choices=["upright", "so3", "hemisphere"],
        help="rotation search (default: upright when --up is given, else so3)",
    )
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--json", help="write the object JSON here instead of stdout")
    f.add_argument("--compact", action="store_true", help="one-line JSON")
    f.set_defaults(func=cmd_fit)

    le = sub.add_parser(
        "learn", help="learn a category shape model from a folder of aligned meshes"
    )
    le.add_argument("mesh_dir")
    le.add_argument("--class", dest="cls", required=True)
    le.add_argument("--out", required=True)
    le.add_argument("--components", type=int, default=8)
    le.add_argument("--alpha", type=float, default=0.01)
    le.add_argument(
        "--beta", type=float, default=None, help="CPD kernel width in metres (default: auto)"
    )
    le.add_argument("--canonical", default="approx", help="exhaustive | approx | an index")
    le.add_argument("--up", default="z", help="the meshes' up axis: x, y, z or X,Y,Z")
    le.add_argument("--centre", choices=["bbox", "none"], default="bbox")
    le.add_argument("--seed", type=int, default=0)
    le.add_argument(
        "--round",
        action="store_true",
        help="the class's real objects are round about their up axis (a can, a bowl): fits keep "
        "the two horizontal scales equal (when the learned shapes are yaw-symmetric)",
    )
    le.set_defaults(func=cmd_learn)

    d = sub.add_parser("demo", help="one-shot grasp demonstrations: add, list, rm")
    dsub = d.add_subparsers(dest="demo_command", required=True)
    da = dsub.add_parser("add", help="record the gripper pose on an object in a saved frame")
    da.add_argument("frame_dir")
    da.add_argument("--class", dest="cls", required=True)
    da.add_argument(
        "--gripper-pose", required=True, help="JSON file: 4x4 gripper pose at grasp time"
    )
    da.add_argument("--name", required=True)
    da.add_argument("--box", help="x0,y0,x1,y1 around the object")
    da.add_argument("--pixel", help="x,y on the object")
    da.add_argument(
        "--world", action="store_true", help="the pose is in the world frame (needs extrinsics)"
    )
    da.add_argument("--gripper", default="robotiq_2f85")
    for sp in (
        da,
        dsub.add_parser("list", help="list the demonstrations"),
        dsub.add_parser("rm", help="remove one"),
    ):
        sp.add_argument(
            "--dir", help="demonstrations folder (default: WARPGRASP_DEMONSTRATIONS_DIR)"
        )
    dsub.choices["rm"].add_argument("name")
    d.set_defaults(func=cmd_demo)

    q = sub.add_parser("place-demo", help="placement demonstrations: add, list, rm")
    qsub = q.add_subparsers(dest="place_demo_command", required=True)
    qa = qsub.add_parser(
        "add",
        help="record a placement from a saved frame: the child placed on the parent, or the "
        "moment before with --motion",
    )
    qa.add_argument("frame_dir")
    qa.add_argument("--child", required=True, help="the object placed: mug, bowl, bottle")
    qa.add_argument("--parent", required=True, help="what it is placed on: mug_tree, mug, open_box")
    qa.add_argument("--name", required=True)
    qa.add_argument("--child-pixel", help="x,y on the child")
    qa.add_argument("--parent-pixel", help="x,y on the parent")
    qa.add_argument(
        "--motion", help="JSON file: 4x4 motion of the child from the frame to its placement"
    )
    qa.add_argument(
        "--pre-place", help="x,y,z metres: where the last motion starts, from the place"
    )
    qa.add_argument(
        "--world", action="store_true", help="motion and pre-place in the world frame (extrinsics)"
    )
    for sp in (
        qa,
        qsub.add_parser("list", help="list the placement demonstrations, bundled and yours"),
        qsub.add_parser("rm", help="remove one of yours"),
    ):
        sp.add_argument(
            "--dir", help="demonstrations folder (default: WARPGRASP_DEMONSTRATIONS_DIR)"
        )
    qsub.choices["rm"].add_argument("name")
    q.set_defaults(func=cmd_place_demo)

    rp = sub.add_parser(
        "replay", help="every frame of a folder of saved frames or a .bag/.db3 recording"
    )
    rp.add_argument("input", help="folder of saved-frame folders, one saved frame, or a recording")
    rp.add_argument("--out", required=True, help="results.jsonl, summary.json, meshes, views")
    rp.add_argument("--server", help="a warpgrasp server URL (else in-process)")
    rp.add_argument("--api-key", help="for --server (default: WARPGRASP_API_KEY)")
    rp.add_argument("--workers", type=int, default=1, help="frames at once (Ray actors with --ray)")
    rp.add_argument(
        "--ray",
        nargs="?",
        const="local",
        metavar="ADDRESS",
        help="run the frames on Ray actors (warpgrasp[ray]): a local cluster, or ADDRESS "
        "(auto, ray://HOST:10001); OUT must be shared storage on a multi-node cluster",
    )
    rp.add_argument(
        "--worker-cpus", type=float, default=1.0, help="with --ray: CPUs (torch threads) each"
    )
    rp.add_argument("--classes", help="comma-separated names to look for")
    rp.add_argument("--max-objects", type=int, default=None)
    rp.add_argument("--meshes", choices=["glb", "ply", "none"], default="glb")
    rp.add_argument("--no-views", action="store_true", help="no HTML views or index.html")
    rp.add_argument("--retry-errors", action="store_true", help="redo frames that failed before")
    rp.add_argument("--seed", type=int, default=0)
    rp.set_defaults(func=cmd_replay)

    rc = sub.add_parser("record", help="capture saved frames from a RealSense D435")
    rc.add_argument("--out", required=True)
    rc.add_argument("--count", type=int, default=1)
    rc.add_argument(
        "--bag", help="also record the stream to this file (.db3 with pyrealsense2 2.59)"
    )
    rc.add_argument("--width", type=int, default=640)
    rc.add_argument("--height", type=int, default=480)
    rc.add_argument("--fps", type=int, default=30)
    rc.add_argument("--every", type=int, default=1, help="keep every N-th frame")
    rc.add_argument("--serial", help="which camera, when several are connected")
    rc.set_defaults(func=cmd_record)

    v = sub.add_parser("view", help="an HTML view of a result: masks, meshes, grippers")
    v.add_argument("result", help="a result JSON (warpgrasp predict --json) or a replay line")
    v.add_argument("--frame", required=True, help="the saved frame it came from")
    v.add_argument("--out", default="view.html")
    v.set_defaults(func=cmd_view)

    m = sub.add_parser("models", help="list the category models available")
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=cmd_models)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        print(f"warpgrasp: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
