"""One-shot demonstrations from the user: record the gripper pose on an object in a frame, keep
it in a folder, and make ``/predict`` transfer it to new instances from then on."""

from __future__ import annotations

import re
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from ..frames import FrameError, RGBDFrame, parse_pose
from ..models.grasping.demonstration import (
    Demonstration,
    DemonstrationError,
    make_demonstration,
    transfer,
)
from ..models.grasping.gripper import GRIPPERS
from ..models.shape.inference import Mode
from .predict import Pipeline
from .shape import support_of


class _Saved(Protocol):
    name: str

    def save(self, path: str | Path) -> Path: ...


D = TypeVar("D", bound=_Saved)

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class DemonstrationStore(Generic[D]):
    """A folder of demonstration files, ``NAME.npz``; safe to use from several threads.
    Grasp demonstrations by default; ``load`` and ``error`` make it a store of another kind
    (the placement demonstrations, in a folder of their own beside them)."""

    def __init__(
        self,
        folder: str | Path,
        load: Callable[[Path], D] = Demonstration.load,  # type: ignore[assignment]
        error: type[ValueError] = DemonstrationError,
    ):
        self.folder = Path(folder).expanduser()
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._load, self._error = load, error

    def check_name(self, name: str) -> None:
        """Raise the store's error unless ``name`` can name a file here."""
        if not NAME.match(name):
            raise self._error(f"name {name!r}: use 1-64 letters, digits, '.', '_' or '-'")

    def _path(self, name: str) -> Path:
        self.check_name(name)
        return self.folder / f"{name}.npz"

    def list(self) -> list[D]:
        out = []
        for p in sorted(self.folder.glob("*.npz")):
            try:
                out.append(self._load(p))
            except self._error:
                continue  # a broken file is skipped, not fatal
        return out

    def signature(self) -> tuple[tuple[str, int, int], ...]:
        """What is in the folder now (name, mtime, size per file): a service compares it
        before each frame, so that a demonstration saved by another process (``warpgrasp demo
        add``, another replica on shared storage) is used without a restart."""
        out = []
        for p in sorted(self.folder.glob("*.npz")):
            try:
                st = p.stat()
            except FileNotFoundError:  # removed while listing
                continue
            out.append((p.name, st.st_mtime_ns, st.st_size))
        return tuple(out)

    def save(self, demo: D) -> Path:
        with self._lock:
            return demo.save(self._path(demo.name))

    def delete(self, name: str) -> bool:
        path = self._path(name)
        with self._lock:
            if not path.exists():
                return False
            path.unlink()
            return True


def pick_object(
    masks: list[np.ndarray],
    box: tuple[float, float, float, float] | None,
    pixel: tuple[int, int] | None,
) -> int:
    """Index of the object a user means: the mask containing ``pixel`` (x, y), or the one that
    covers most of ``box``; with neither, the only object."""
    if not masks:
        raise DemonstrationError("no object was found in the frame")
    if pixel is not None:
        x, y = pixel
        for i, m in enumerate(masks):
            if 0 <= y < m.shape[0] and 0 <= x < m.shape[1] and m[y, x]:
                return i
        raise DemonstrationError(f"no object at pixel ({x}, {y})")
    if box is not None:
        x0, y0, x1, y1 = (round(float(v)) for v in box)
        overlap = [int(m[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)].sum()) for m in masks]
        if max(overlap) == 0:
            raise DemonstrationError(f"no object inside box {box}")
        return int(np.argmax(overlap))
    if len(masks) > 1:
        raise DemonstrationError(
            f"{len(masks)} objects in the frame: say which with a box or a pixel"
        )
    return 0


def record_demonstration(
    pipeline: Pipeline,
    frame: RGBDFrame,
    category: str,
    gripper_pose: Any,
    name: str,
    box: tuple[float, float, float, float] | None = None,
    pixel: tuple[int, int] | None = None,
    gripper: str = "robotiq_2f85",
    world: bool = False,
) -> Demonstration:
    """Fit the chosen object and record what the gripper at ``gripper_pose`` (camera frame, or
    world frame with ``world`` and the frame's extrinsics) holds of it. ``gripper_pose``: any
    form :func:`~warpgrasp.frames.parse_pose` takes (a 4x4 matrix, or a result's pose object)."""
    try:
        pose = parse_pose(gripper_pose, "gripper_pose")
    except FrameError as exc:
        raise DemonstrationError(str(exc)) from None
    if world:
        if frame.camera.extrinsics is None:
            raise DemonstrationError("a world-frame gripper_pose needs camera.extrinsics")
        pose = np.linalg.inv(frame.camera.extrinsics) @ pose
    known = {**GRIPPERS, pipeline.grasps.gripper.name: pipeline.grasps.gripper}
    if gripper not in known:
        raise DemonstrationError(f"unknown gripper {gripper!r}; known: {sorted(known)}")
    cat = pipeline.shapes.category_for(category)
    if cat is None:
        raise DemonstrationError(
            f"no shape model for {category!r}; available: {sorted(pipeline.shapes.fitters)}"
        )
    seen = pipeline.perception(frame, [category])
    idx = pick_object([o.mask for o in seen.objects], box, pixel)
    obj = seen.objects[idx]
    up = seen.plane.normal if seen.plane is not None else None
    mode: Mode = "upright" if up is not None else "so3"
    fitter = pipeline.shapes.fitters[cat]
    # fitted as /predict fits it (with the frame's free space), so that the demonstration is
    # recorded on the shape the predictions will warp it from
    config = replace(pipeline.shapes.fit_config, mode=mode)
    fit = fitter.fit(obj.points, up, config, obj.free_space, support_of(obj))
    if up is not None:  # its yaw settled as /predict settles it (a mug's handle)
        fit = pipeline.shapes.settle_yaw(cat, fit, obj, up)
    g = known[gripper]
    demo = make_demonstration(name, cat, g, pose, fit.completed, fit.pose, fit.latent, fit.scale)
    # the paper's check of a demonstration: predict it back from a second, independent fit of
    # the same object; a demonstration that does not predict itself is ranked lower
    refit = fitter.fit(obj.points, up, replace(config, seed=1), obj.free_space, support_of(obj))
    if up is not None:
        refit = pipeline.shapes.settle_yaw(cat, refit, obj, up, seed=1)
    back = transfer(demo, refit.completed, g)
    # None when the second fit cannot carry it at all (no finite figure to give; JSON has none)
    err = None if back is None else float(np.linalg.norm(back.pose[:3, 3] - pose[:3, 3]))
    demo.metadata.update(
        {
            "source": "user",
            "self_error_mm": None if err is None else round(err * 1000, 2),
            "frame_id": frame.frame_id,
            "fit_observed_mm": round(fit.observed_chamfer_m * 1000, 2),
        }
    )
    return demo
