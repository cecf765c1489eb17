"""RGB-D frames: the in-memory type, the saved-frame folder, and decoding of uploads.

Saved frame (ARCHITECTURE.md): ``color.png`` (8-bit RGB), ``depth.png`` (16-bit, aligned to
color, 0 = no reading), ``camera.json`` ({width, height, fx, fy, cx, cy, depth_scale}, optional
extrinsics camera->world 4x4, serial, timestamp). Every check raises :class:`FrameError` naming
the field and the problem.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

MAX_PIXELS = 4096 * 4096  # larger images are refused (decompression bombs, absurd uploads)


class FrameError(ValueError):
    """A frame input is malformed. ``field`` names the part (color, depth, camera, camera.fx …)."""

    def __init__(self, field_name: str, problem: str):
        super().__init__(f"{field_name}: {problem}")
        self.field = field_name
        self.problem = problem


def rigid_transform(value: Any, field_name: str) -> np.ndarray:
    """``value`` as a (4, 4) float64 rigid transform (orthonormal rotation, last row 0 0 0 1),
    or a :class:`FrameError` naming ``field_name``."""
    try:
        e = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:  # ragged lists, text, objects
        raise FrameError(field_name, f"must be a finite 4x4 matrix of numbers ({exc})") from None
    if e.shape != (4, 4) or not np.isfinite(e).all():
        raise FrameError(field_name, f"must be a finite 4x4 matrix, got shape {e.shape}")
    r = e[:3, :3]
    if (
        not np.allclose(r @ r.T, np.eye(3), atol=1e-3)
        or np.linalg.det(r) < 0
        or not np.allclose(e[3], [0, 0, 0, 1])
    ):
        raise FrameError(
            field_name, "must be a rigid transform (orthonormal rotation, last row 0 0 0 1)"
        )
    return e


def parse_pose(value: Any, field_name: str) -> np.ndarray:
    """A pose in any form the project writes one, as a (4, 4) rigid transform: a 4x4 matrix
    (nested lists or an array), or the :class:`~warpgrasp.results.Pose` object of a result,
    ``{"matrix": ...}`` or ``{"position": [x, y, z], "quaternion_xyzw": [x, y, z, w]}`` (when
    both are given they must agree). Anything else is a :class:`FrameError` naming
    ``field_name`` and what was wrong, so a grasp's ``pose`` copied from a ``/predict`` answer
    can be handed back as it is (the ``Pose`` model itself too)."""
    if hasattr(value, "model_dump"):  # a pydantic Pose
        value = value.model_dump()
    if isinstance(value, Mapping):
        unknown = set(value) - {"matrix", "position", "quaternion_xyzw"}
        if unknown:
            raise FrameError(field_name, f"unknown keys {sorted(unknown)}")
        from_parts = None
        if "position" in value or "quaternion_xyzw" in value:
            from_parts = _pose_from_parts(value, field_name)
        if "matrix" in value:
            m = rigid_transform(value["matrix"], f"{field_name}.matrix")
            if from_parts is not None and not np.allclose(m, from_parts, atol=1e-4):
                raise FrameError(
                    field_name, "matrix and position/quaternion_xyzw describe different poses"
                )
            return m
        if from_parts is None:
            raise FrameError(
                field_name, "needs matrix, or position and quaternion_xyzw (got an empty object)"
            )
        return from_parts
    if isinstance(value, (str, bytes)):
        raise FrameError(field_name, "must be a 4x4 matrix or a pose object, not text")
    return rigid_transform(value, field_name)


def _pose_from_parts(value: Mapping[str, Any], field_name: str) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    try:
        t = np.asarray(value["position"], dtype=np.float64)
        q = np.asarray(value["quaternion_xyzw"], dtype=np.float64)
    except KeyError as exc:
        raise FrameError(
            field_name, f"position and quaternion_xyzw go together; {exc} is missing"
        ) from None
    except (TypeError, ValueError) as exc:
        raise FrameError(
            field_name, f"position and quaternion_xyzw must be numbers ({exc})"
        ) from None
    if t.shape != (3,) or not np.isfinite(t).all():
        raise FrameError(f"{field_name}.position", f"must be 3 finite numbers, got shape {t.shape}")
    if q.shape != (4,) or not np.isfinite(q).all() or not 0.99 < np.linalg.norm(q) < 1.01:
        raise FrameError(f"{field_name}.quaternion_xyzw", "must be a unit quaternion [x, y, z, w]")
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(q).as_matrix()  # scipy's order is [x, y, z, w] too
    m[:3, 3] = t
    return m


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the color image (depth is aligned to it)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 0.001  # metres per depth unit
    extrinsics: np.ndarray | None = None  # (4, 4) camera -> world
    serial: str | None = None
    timestamp: float | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= 16384:
                raise FrameError(
                    f"camera.{name}", f"must be an integer pixel count in 1..16384, got {v!r}"
                )
        for name in ("fx", "fy", "cx", "cy", "depth_scale"):
            v = getattr(self, name)
            if (
                not isinstance(v, (int, float, np.floating, np.integer))
                or isinstance(v, bool)
                or not np.isfinite(v)
            ):
                raise FrameError(f"camera.{name}", f"must be a finite number, got {v!r}")
        for name in ("fx", "fy"):
            v = float(getattr(self, name))
            # focal lengths from ~10° to ~170° field of view
            if not 0.05 * self.width <= v <= 20.0 * max(self.width, self.height):
                raise FrameError(
                    f"camera.{name}",
                    f"{v} px is implausible for a {self.width}x{self.height} image",
                )
        if not -0.5 * self.width <= self.cx <= 1.5 * self.width:
            raise FrameError(
                "camera.cx", f"{self.cx} is far outside the {self.width}-pixel-wide image"
            )
        if not -0.5 * self.height <= self.cy <= 1.5 * self.height:
            raise FrameError(
                "camera.cy", f"{self.cy} is far outside the {self.height}-pixel-tall image"
            )
        if not 1e-6 <= self.depth_scale <= 0.1:
            raise FrameError(
                "camera.depth_scale",
                f"{self.depth_scale} m per unit is not sane (expected 1e-6..0.1, "
                "e.g. 0.001 for millimetres)",
            )
        if self.extrinsics is not None:
            e = rigid_transform(self.extrinsics, "camera.extrinsics")
            object.__setattr__(self, "extrinsics", e)

    @property
    def matrix(self) -> np.ndarray:
        """K (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
        }
        out["width"], out["height"] = int(self.width), int(self.height)
        if self.extrinsics is not None:
            out["extrinsics"] = np.asarray(self.extrinsics).tolist()
        if self.serial is not None:
            out["serial"] = self.serial
        if self.timestamp is not None:
            out["timestamp"] = self.timestamp
        return out

    @classmethod
    def from_json(cls, data: Any) -> CameraIntrinsics:
        """From the camera.json dict (or its text); unknown keys are an error, to catch typos."""
        if isinstance(data, (str, bytes)):
            try:
                data = json.loads(data)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise FrameError("camera", f"not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise FrameError("camera", f"must be a JSON object, got {type(data).__name__}")
        required = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
        missing = [k for k in required if k not in data]
        if missing:
            raise FrameError("camera", f"missing {', '.join(missing)}")
        unknown = sorted(set(data) - set(required) - {"extrinsics", "serial", "timestamp"})
        if unknown:
            raise FrameError("camera", f"unknown keys {unknown}")
        for k in ("width", "height"):
            v = data[k]
            if isinstance(v, float) and v.is_integer():
                data = {**data, k: int(v)}
        ext = data.get("extrinsics")
        if ext is not None:
            try:
                ext = np.asarray(ext, dtype=np.float64)
            except (TypeError, ValueError):
                raise FrameError("camera.extrinsics", "must be a 4x4 array of numbers") from None
        ts = data.get("timestamp")
        if ts is not None and (not isinstance(ts, (int, float)) or isinstance(ts, bool)):
            raise FrameError("camera.timestamp", f"must be a number, got {ts!r}")
        return cls(
            width=data["width"],
            height=data["height"],
            fx=data["fx"],
            fy=data["fy"],
            cx=data["cx"],
            cy=data["cy"],
            depth_scale=data["depth_scale"],
            extrinsics=ext,
            serial=None if data.get("serial") is None else str(data["serial"]),
            timestamp=ts,
        )


@dataclass(frozen=True)
class RGBDFrame:
    """One aligned RGB-D frame. color (H, W, 3) uint8 RGB; depth (H, W) uint16 raw units."""

    color: np.ndarray
    depth: np.ndarray
    camera: CameraIntrinsics
    frame_id: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c, d, cam = self.color, self.depth, self.camera
        if not isinstance(c, np.ndarray) or c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
            raise FrameError(
                "color",
                f"must be an (H, W, 3) uint8 RGB image, got {getattr(c, 'shape', None)} "
                f"{getattr(c, 'dtype', type(c))}",
            )
        if not isinstance(d, np.ndarray) or d.ndim != 2 or d.dtype != np.uint16:
            raise FrameError(
                "depth",
                f"must be an (H, W) uint16 image, got {getattr(d, 'shape', None)} "
                f"{getattr(d, 'dtype', type(d))}",
            )
        if c.shape[:2] != d.shape:
            raise FrameError(
                "depth",
                f"is {d.shape[1]}x{d.shape[0]} but color is {c.shape[1]}x{c.shape[0]}: "
                "depth must be aligned to color",
            )
        if (cam.height, cam.width) != d.shape:
            raise FrameError(
                "camera",
                f"says {cam.width}x{cam.height} but the images are {d.shape[1]}x{d.shape[0]}",
            )
        if not (d > 0).any():
            raise FrameError("depth", "has no valid readings (all zero)")

    @cached_property
    def depth_m(self) -> np.ndarray:
        """Depth in metres (H, W) float32, read-only; 0 where there is no reading. Computed
        once: perception asks for it dozens of times a frame."""
        depth = self.depth.astype(np.float32) * np.float32(self.camera.depth_scale)
        depth.flags.writeable = False
        return depth

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the cached metric depth (a frame sent to a worker stays its size)."""
        return {k: v for k, v in self.__dict__.items() if k != "depth_m"}

    # --- saved-frame folders --------------------------------------------------------------
    @classmethod
    def load(cls, folder: str | Path) -> RGBDFrame:
        folder = Path(folder)
        if not folder.is_dir():
            raise FrameError("frame", f"folder not found: {folder}")
        color_path = next(
            (folder / n for n in ("color.png", "color.jpg") if (folder / n).is_file()),
            folder / "color.png",
        )
        paths = {
            "color": color_path,
            "depth": folder / "depth.png",
            "camera": folder / "camera.json",
        }
        for name, p in paths.items():
            if not p.is_file():
                raise FrameError(name, f"missing file {p}")
        camera = CameraIntrinsics.from_json(paths["camera"].read_text())
        return cls(
            color=decode_color(color_path.read_bytes()),
            depth=decode_depth(paths["depth"].read_bytes()),
            camera=camera,
            frame_id=folder.name,
        )

    @classmethod
    def from_realsense(cls, frameset: Any, align: Any = None, frame_id: str = "") -> RGBDFrame:
        """From a pyrealsense2 frameset, for your own capture loop: depth aligned to color, the
        color intrinsics and the depth units of the device (``warpgrasp.clients.realsense``)."""
        from .clients.realsense import frame_from_realsense

        return frame_from_realsense(frameset, align, frame_id)

    def save(self, folder: str | Path) -> Path:
        """Write color.png, depth.png and camera.json (camera.json last: a folder with it is complete)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        Image.fromarray(self.color, "RGB").save(folder / "color.png")
        Image.fromarray(self.depth).save(folder / "depth.png")
        tmp = folder / "camera.json.partial"
        tmp.write_text(json.dumps(self.camera.to_json(), indent=1))
        tmp.replace(folder / "camera.json")
        return folder


def _open_image(data: bytes, field_name: str) -> Image.Image:
    if not data:
        raise FrameError(field_name, "is empty")
    try:
        img = Image.open(io.BytesIO(data))
        if img.width * img.height > MAX_PIXELS:
            raise FrameError(
                field_name, f"{img.width}x{img.height} is larger than {MAX_PIXELS} pixels"
            )
        img.load()
    except FrameError:
        raise
    except Image.DecompressionBombError:
        raise FrameError(field_name, "image is too large") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise FrameError(field_name, f"not a readable image ({exc})") from None
    if img.width == 0 or img.height == 0:
        raise FrameError(field_name, "image has no pixels")
    return img


def decode_color(data: bytes) -> np.ndarray:
    """PNG or JPEG bytes -> (H, W, 3) uint8 RGB."""
    img = _open_image(data, "color")
    if img.format not in ("PNG", "JPEG"):
        raise FrameError("color", f"must be PNG or JPEG, got {img.format}")
    if img.mode in ("I;16", "I;16B", "I", "F"):
        raise FrameError("color", f"is a {img.mode} image; expected 8-bit RGB")
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


def decode_depth(data: bytes) -> np.ndarray:
    """16-bit single-channel PNG bytes -> (H, W) uint16."""
    img = _open_image(data, "depth")
    if img.format != "PNG":
        raise FrameError("depth", f"must be a 16-bit PNG, got {img.format}")
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise FrameError(
            "depth",
            f"must be a 16-bit single-channel PNG, got mode {img.mode} "
            "(an 8-bit depth image loses the range)",
        )
    arr = np.asarray(img)
    if arr.ndim != 2:
        raise FrameError("depth", f"must be single-channel, got shape {arr.shape}")
    if arr.dtype != np.uint16:
        if arr.min() < 0 or arr.max() > 65535:
            raise FrameError("depth", "values out of the 16-bit range")
        arr = arr.astype(np.uint16)
    return arr


def encode_png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()
