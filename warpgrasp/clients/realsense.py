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

import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..frames import CameraIntrinsics, RGBDFrame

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
        fx=float(intr.fx),
        fy=float(intr.fy),
        cx=float(intr.ppx),
        cy=float(intr.ppy),
        depth_scale=float(depth.get_units()),
        serial=serial,
        timestamp=float(frameset.get_timestamp()) / 1000.0,
    )
    return RGBDFrame(
        color=_color_rgb(color),
        depth=np.array(np.asanyarray(depth.get_data()), dtype=np.uint16),
        camera=camera,
        frame_id=frame_id,
    )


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
    needed). Frame ids are ``<stem>_<index:06d>``, so a replay can resume by id."""
    path = Path(path)
    if not path.is_file():
        raise RealSenseError(f"recording not found: {path}")
    if path.suffix.lower() not in RECORDING_SUFFIXES:
        raise RealSenseError(f"{path}: a recording must be .bag or .db3, got {path.suffix!r}")
    rs = _rs()
    pipeline, config = rs.pipeline(), rs.config()
    try:
        config.enable_device_from_file(str(path), repeat_playback=False)
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise RealSenseError(
            f"{path}: cannot play this recording ({exc}); it needs depth and color streams"
        ) from exc
    try:
        device = profile.get_device()
        device.as_playback().set_real_time(False)  # every frame, as fast as we consume them
        serial = (
            device.get_info(rs.camera_info.serial_number)
            if device.supports(rs.camera_info.serial_number)
            else None
        )
        playback = device.as_playback()
        align = rs.align(rs.stream.color)
        index, idle = 0, 0.0
        while True:
            ok, frameset = pipeline.try_wait_for_frames(500)
            if ok:
                idle = 0.0
                yield frame_from_realsense(frameset, align, f"{path.stem}_{index:06d}", serial)
                index += 1
                continue
            # The last frameset can come well after the one before it: stop only once the
            # playback says it reached the end and a second more brought nothing.
            idle += 0.5
            stopped = playback.current_status() == rs.playback_status.stopped
            if (stopped and idle >= 1.0) or idle >= timeout_s:
                return
    finally:
        pipeline.stop()


def write_recording(frames: Iterable[RGBDFrame], path: str | Path, fps: int = 30) -> Path:
    """Write frames to a ``.db3`` recording through a pyrealsense2 software device, the same
    recorder a camera uses, so it plays back through ``iter_recording`` like a real one.
    All frames must share one camera (intrinsics and depth scale); extrinsics are not recorded.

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
    kept = 0
    for attempt in range(3):
        _record_frames(rs, todo, path, fps, pace_s=0.02 * 3**attempt)
        kept = sum(1 for _ in iter_recording(path))
        if kept == len(todo):
            return path
    path.unlink(missing_ok=True)
    raise RealSenseError(f"{path}: the recorder kept {kept} of {len(todo)} frames; not written")


def _record_frames(rs: Any, todo: list[RGBDFrame], path: Path, fps: int, pace_s: float) -> None:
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
    # Depth and color share one optical frame (the saved frame is already aligned).
    profiles[0].register_extrinsics_to(profiles[1], _identity_extrinsics(rs))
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


def _identity_extrinsics(rs: Any) -> Any:
    e = rs.extrinsics()
    e.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    e.translation = [0.0, 0.0, 0.0]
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
