"""Intel RealSense (D435) frames: live capture, recordings played back without a camera, and
recordings written from saved frames.

pyrealsense2 is an optional extra (``pip install 'warpgrasp[realsense]'``) and is imported only
when one of these functions runs. Depth is always aligned to color with ``rs.align``, and the
intrinsics and depth scale come from the device or recording itself, never from defaults.

Recordings: librealsense 2.59 writes ROS 2 ``.db3`` files (``rs.recorder`` refuses a ``.bag``
name); playback takes ``.db3``, and ``.bag`` (ROS 1, from older SDKs and the RealSense Viewer)
goes through the same call — untested here, as no such recording is available to the project.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..frames import CameraIntrinsics, FrameError, RGBDFrame, rigid_transform

INSTALL_HINT = "pip install 'warpgrasp[realsense]'  (the pyrealsense2 wheel from PyPI)"
RECORDING_SUFFIXES = (".bag", ".db3")


class RealSenseError(RuntimeError):
    """No camera, no pyrealsense2, or a recording that cannot be read; the message says which."""


def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RealSenseError(f"pyrealsense2 is not installed: {INSTALL_HINT}") from exc
    return rs


def _color_rgb(color_frame: Any) -> np.ndarray:
    """The color image as (H, W, 3) uint8 RGB, whatever 8-bit layout the stream used."""
    rs = _rs()
    fmt = color_frame.profile.format()
    arr = np.asanyarray(color_frame.get_data())
    if fmt == rs.format.rgb8:
        return np.array(arr, dtype=np.uint8)
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(arr[..., ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(arr[..., :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(arr[..., 2::-1])
    raise RealSenseError(
        f"color stream format {fmt} is not supported: record color as rgb8, bgr8, rgba8 or bgra8"
    )


def frame_from_realsense(
    frameset: Any, align: Any = None, frame_id: str = "", serial: str | None = None
) -> RGBDFrame:
    """One ``RGBDFrame`` from a pyrealsense2 frameset: depth aligned to color (pass a reused
    ``rs.align(rs.stream.color)`` in a loop; one is made otherwise), the color stream's
    intrinsics, and the depth frame's own units as ``depth_scale``."""
    rs = _rs()
    depth, color = frameset.get_depth_frame(), frameset.get_color_frame()
    if not depth or not color:
        raise RealSenseError("the frameset needs both a depth and a color frame")
    if not _already_aligned(depth.profile, color.profile):
        aligned = (align or rs.align(rs.stream.color)).process(frameset)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
    intr = color.profile.as_video_stream_profile().intrinsics
    camera = CameraIntrinsics(
        width=int(intr.width),
        height=int(intr.height),
        fx=_f32(intr.fx),
        fy=_f32(intr.fy),
        cx=_f32(intr.ppx),
        cy=_f32(intr.ppy),
        depth_scale=_f32(depth.get_units()),
        serial=serial,
        timestamp=float(frameset.get_timestamp()) / 1000.0,
    )
    return RGBDFrame(
        color=_color_rgb(color),
        depth=np.array(np.asanyarray(depth.get_data()), dtype=np.uint16),
        camera=camera,
        frame_id=frame_id,
    )


def _f32(value: float) -> float:
    """A librealsense float32 as the decimal it was set from (0.001, not 0.0010000000474974513):
    the shortest decimal that rounds to the same float32, so that a recording of saved frames
    plays back with the very intrinsics and depth scale they had."""
    return float(str(np.float32(value)))


def _already_aligned(depth_profile: Any, color_profile: Any) -> bool:
    """True when depth is already in the color camera's pixels (same intrinsics, identity
    extrinsics), as in recordings of saved frames: ``rs.align`` would only resample it and move
    edge pixels."""
    d = depth_profile.as_video_stream_profile().intrinsics
    c = color_profile.as_video_stream_profile().intrinsics
    same = (d.width, d.height) == (c.width, c.height) and np.allclose(
        [d.fx, d.fy, d.ppx, d.ppy], [c.fx, c.fy, c.ppx, c.ppy], atol=1e-3
    )
    if not same:
        return False
    try:
        e = depth_profile.get_extrinsics_to(color_profile)
    except RuntimeError:
        return False
    return bool(
        np.allclose(e.rotation, np.eye(3).ravel(), atol=1e-6)
        and np.allclose(e.translation, 0, atol=1e-6)
    )


def iter_recording(path: str | Path, timeout_s: float = 10.0) -> Iterator[RGBDFrame]:
    """Every frame of a ``.bag``/``.db3`` recording, in order, as fast as it decodes (no camera
    needed). Frame ids are ``<stem>_<index:06d>``, so a replay can resume by id. A playback
    that delivers nothing for ``timeout_s`` before reaching its end raises ``RealSenseError``.

    Why not ``rs.pipeline``: a pipeline plays a file in real time until ``set_real_time(False)``
    can be called on the device it made, after it started; a consumer busy elsewhere then lost
    the first frameset (measured: 1 playback in 30 under load, and the replay of that recording
    silently began at its second frame). Here the playback device is loaded and switched to
    non-real-time before any sensor starts, and the sensors' own callbacks (which the playback
    device calls for every recorded frame, waiting on them when not in real time) feed a small
    queue; depth and color are paired by timestamp, then aligned as a live camera's are."""
    path = Path(path)
    if not path.is_file():
        raise RealSenseError(f"recording not found: {path}")
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise RealSenseError(f"{path}: a recording must be .bag or .db3, got {path.suffix!r}")
    rs = _rs()
    ctx = rs.context()
    try:
        device = ctx.load_device(str(path))
    except RuntimeError as exc:
        raise RealSenseError(f"{path}: cannot play this recording ({exc})") from exc
    playback = device.as_playback()
    playback.set_real_time(False)  # before anything streams: every frame waits for us
    serial = (
        device.get_info(rs.camera_info.serial_number)
        if device.supports(rs.camera_info.serial_number)
        else None
    )
    wanted: dict[Any, Any] = {rs.stream.depth: None, rs.stream.color: None}
    opened = []
    for sensor in device.query_sensors():
        profiles = [p for p in sensor.get_stream_profiles() if p.stream_type() in wanted]
        if profiles:
            opened.append((sensor, profiles))
            for p in profiles:
                wanted[p.stream_type()] = p
    if any(p is None for p in wanted.values()):
        ctx.unload_device(str(path))
        raise RealSenseError(
            f"{path}: cannot play this recording: it needs depth and color streams"
        )
    arrived: queue.Queue[Any] = queue.Queue(maxsize=4)  # librealsense lends few frames
    closing = threading.Event()

    def on_frame(frame: Any) -> None:  # on the playback's thread: waiting here paces the file
        while not closing.is_set():
            try:
                arrived.put(frame, timeout=0.1)
                return
            except queue.Full:
                continue

    was_opened, started = [], []
    try:
        # Paused while the sensors start: the file is read from the first sensor's start, and
        # a sensor not started yet drops its frames (measured: the first two color frames).
        playback.pause()
        for sensor, profiles in opened:
            sensor.open(profiles)
            was_opened.append(sensor)
            sensor.start(on_frame)
            started.append(sensor)
        playback.resume()
        period = 1.0 / max(1, min(p.fps() for p in wanted.values()))
        pairs = _pair_by_time(_frames_until_end(rs, playback, arrived, timeout_s, path), period)
        compose = _Composer(rs)
        align = rs.align(rs.stream.color)
        for index, (depth, color) in enumerate(pairs):
            frameset = compose(depth, color)
            yield frame_from_realsense(frameset, align, f"{path.stem}_{index:06d}", serial)
    finally:
        closing.set()
        for sensor in started:
            sensor.stop()
        for sensor in was_opened:
            sensor.close()
        ctx.unload_device(str(path))


def _frames_until_end(
    rs: Any, playback: Any, arrived: queue.Queue[Any], timeout_s: float, path: Path
) -> Iterator[tuple[bool, float, Any]]:
    """(is_depth, timestamp in ms, frame) for every recorded depth and color frame, in file
    order, until the playback reports its end and nothing more arrives."""
    waited = 0.0
    while True:
        try:
            frame = arrived.get(timeout=0.5)
        except queue.Empty:
            if playback.current_status() == rs.playback_status.stopped:
                return
            waited += 0.5
            if waited >= timeout_s:
                raise RealSenseError(
                    f"{path}: no frame for {timeout_s:.0f} s and the playback is not at its end"
                ) from None
            continue
        waited = 0.0
        yield frame.profile.stream_type() == rs.stream.depth, frame.get_timestamp(), frame


def _pair_by_time(
    frames: Iterable[tuple[bool, float, Any]], period_s: float
) -> Iterator[tuple[Any, Any]]:
    """(depth, color) pairs by timestamp from frames that are in time order within each
    stream (the two streams' callbacks run on their own threads, so one may run ahead): the
    oldest frames of the two streams pair when within half a frame period (a D435 runs depth
    and color unsynchronised at one rate; a recording of saved frames has them equal), and
    the older of two that do not is skipped, as a camera's syncer would."""
    # a stream far ahead of the other drops its oldest (librealsense lends a few frames only)
    waiting: dict[bool, deque[tuple[float, Any]]] = {True: deque(maxlen=8), False: deque(maxlen=8)}
    tolerance_ms = 500.0 * period_s
    for is_depth, stamp, frame in frames:
        waiting[is_depth].append((stamp, frame))
        depths, colors = waiting[True], waiting[False]
        while depths and colors:
            (td, depth), (tc, color) = depths[0], colors[0]
            if abs(td - tc) <= tolerance_ms:
                depths.popleft()
                colors.popleft()
                yield depth, color
            elif td < tc:
                depths.popleft()
            else:
                colors.popleft()


class _Composer:
    """A depth and a color frame as one frameset, the form ``rs.align`` and
    ``frame_from_realsense`` take (pyrealsense2 makes framesets only inside a processing
    block)."""

    def __init__(self, rs: Any):
        self._color: Any = None
        self._out = rs.frame_queue(1, keep_frames=True)
        self._block = rs.processing_block(self._combine)
        self._block.start(self._out)

    def _combine(self, frame: Any, source: Any) -> None:
        source.frame_ready(source.allocate_composite_frame([frame, self._color]))

    def __call__(self, depth: Any, color: Any) -> Any:
        self._color = color
        self._block.invoke(depth)
        self._color = None
        return self._out.wait_for_frame().as_frameset()


def write_recording(
    frames: Iterable[RGBDFrame],
    path: str | Path,
    fps: int = 30,
    depth_to_color: np.ndarray | None = None,
) -> Path:
    """Write frames to a ``.db3`` recording through a pyrealsense2 software device, the same
    recorder a camera uses, so it plays back through ``iter_recording`` like a real one.
    All frames must share one camera (intrinsics and depth scale); extrinsics are not recorded.
    ``depth_to_color`` (4x4, metres) records the depth as seen by its own sensor at that pose
    from the color camera, as a D435's is (playback then aligns it); by default depth and
    color share one optical frame, as in saved frames.

    The recorder drops frames when its writer falls behind (seen on a loaded 2-core machine),
    so the file is played back and counted; a short one is written again, paced more slowly,
    and a recording that still lacks frames raises instead of looking complete."""
    rs = _rs()
    path = Path(path)
    if path.suffix.lower() != ".db3":
        raise RealSenseError(
            f"{path}: pyrealsense2 {rs.__version__} records ROS 2 .db3 files only; "
            "name the output *.db3"
        )
    todo = list(frames)
    if not todo:
        raise RealSenseError("no frames to record")
    if depth_to_color is not None:
        try:
            depth_to_color = rigid_transform(depth_to_color, "depth_to_color")
        except FrameError as exc:
            raise RealSenseError(f"{exc} (metres)") from None
    kept = 0
    for attempt in range(3):
        _record_frames(rs, todo, path, fps, 0.02 * 3**attempt, depth_to_color)
        kept = sum(1 for _ in iter_recording(path))
        if kept == len(todo):
            return path
    path.unlink(missing_ok=True)
    raise RealSenseError(f"{path}: the recorder kept {kept} of {len(todo)} frames; not written")


def _record_frames(
    rs: Any,
    todo: list[RGBDFrame],
    path: Path,
    fps: int,
    pace_s: float,
    depth_to_color: np.ndarray | None,
) -> None:
    cam = todo[0].camera
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)

    intr = rs.intrinsics()
    intr.width, intr.height = cam.width, cam.height
    intr.fx, intr.fy, intr.ppx, intr.ppy = cam.fx, cam.fy, cam.cx, cam.cy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    device = rs.software_device()
    sensors, profiles = [], []
    for uid, (name, stream, fmt, bpp) in enumerate(
        [
            ("Depth", rs.stream.depth, rs.format.z16, 2),
            ("Color", rs.stream.color, rs.format.rgb8, 3),
        ]
    ):
        sensor = device.add_sensor(name)
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = stream, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = cam.width, cam.height, fps, bpp, fmt
        vs.intrinsics = intr
        profiles.append(sensor.add_video_stream(vs))
        sensors.append(sensor)
    sensors[0].add_read_only_option(rs.option.depth_units, float(cam.depth_scale))
    profiles[0].register_extrinsics_to(profiles[1], _extrinsics(rs, depth_to_color))
    if cam.serial:
        device.register_info(rs.camera_info.serial_number, cam.serial)

    recorder = rs.recorder(str(path), device)
    syncer = rs.syncer()
    for sensor, profile in zip(sensors, profiles, strict=True):
        sensor.open(profile)
        sensor.start(syncer)
    try:
        for i, frame in enumerate(todo):
            if _intrinsics(frame.camera) != _intrinsics(cam):
                raise RealSenseError(f"frame {i} has other intrinsics than frame 0")
            for sensor, profile, data, bpp in (
                (sensors[0], profiles[0], frame.depth, 2),
                (sensors[1], profiles[1], frame.color, 3),
            ):
                vf = rs.software_video_frame()
                vf.pixels = np.ascontiguousarray(data)
                vf.bpp, vf.stride = bpp, cam.width * bpp
                vf.timestamp = i * 1000.0 / fps
                vf.domain = rs.timestamp_domain.hardware_clock
                vf.frame_number = i
                vf.profile = profile.as_video_stream_profile()
                sensor.on_video_frame(vf)
            time.sleep(pace_s)  # let the recorder's writer thread keep up
        time.sleep(0.3)  # and write the last frames before the sensors stop
    finally:
        for sensor in sensors:
            sensor.stop()
            sensor.close()
        del recorder  # closes the file


def _intrinsics(cam: CameraIntrinsics) -> tuple[float, ...]:
    return (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.depth_scale)


def _extrinsics(rs: Any, pose: np.ndarray | None) -> Any:
    """A rigid transform (4x4, metres; identity when None) as librealsense's extrinsics, whose
    rotation is stored column-major."""
    pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
    e = rs.extrinsics()
    e.rotation = [float(v) for v in pose[:3, :3].T.ravel()]
    e.translation = [float(v) for v in pose[:3, 3]]
    return e


def record(
    out_dir: str | Path,
    count: int,
    recording: str | Path | None = None,
    width: int = 640,
    height: int = 480,
    fps: int = 30,
    warmup: int = 30,
    every: int = 1,
    serial: str | None = None,
    progress: Any = None,
) -> list[Path]:
    """Capture ``count`` frames from a connected camera into saved-frame folders
    ``out_dir/frame_000000`` ... (and the whole stream to ``recording`` when given), after
    ``warmup`` frames for auto-exposure, keeping every ``every``-th frame."""
    rs = _rs()
    devices = rs.context().query_devices()
    if len(devices) == 0:
        raise RealSenseError(
            "no RealSense camera found: plug in the D435 (USB 3 port and cable), check "
            "`rs-enumerate-devices`, and that no other program holds it"
        )
    if count < 1 or every < 1:
        raise RealSenseError("count and every must be at least 1")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    if recording is not None:
        config.enable_record_to_file(str(recording))
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise RealSenseError(f"cannot start the camera at {width}x{height}@{fps}: {exc}") from exc
    saved: list[Path] = []
    try:
        cam_serial = profile.get_device().get_info(rs.camera_info.serial_number)
        align = rs.align(rs.stream.color)
        for _ in range(warmup):
            pipeline.wait_for_frames()
        n = 0
        while len(saved) < count:
            frameset = pipeline.wait_for_frames()
            n += 1
            if (n - 1) % every:
                continue
            frame = frame_from_realsense(frameset, align, f"frame_{len(saved):06d}", cam_serial)
            saved.append(frame.save(out_dir / frame.frame_id))
            if progress is not None:
                progress(len(saved), count)
    finally:
        pipeline.stop()
    return saved
