"""The whole pipeline: RGB-D frame -> objects with label, mask, mesh, pose (and grasps)."""

from __future__ import annotations

import base64
import io
import time
import uuid

import numpy as np

from ..frames import RGBDFrame
from ..models.grasping.demonstration import Demonstration
from ..models.grasping.gripper import ROBOTIQ_2F85, Gripper
from ..models.placing.demonstration import PlaceDemonstration
from ..models.shape.model import ShapeModel
from ..results import (
    Grasp,
    MaskRLE,
    Mesh,
    ObjectResult,
    PlaceRequest,
    PlaceResult,
    Pose,
    PredictOptions,
    PredictResult,
)
from .clouds import backproject, voxel_downsample
from .grasp import SCENE_VOXEL_M, GraspStage
from .perception import Perception
from .shape import ShapeStage, shaped_result


def bundled_demonstrations(categories: list[str]) -> dict[str, list[Demonstration]]:
    from ..models.zoo.demos import load_bundled

    return {c: load_bundled(c) for c in categories}


class Pipeline:
    """Perception, shape, grasps, per frame. Call it from one worker thread at a time."""

    def __init__(
        self,
        shape_models: dict[str, ShapeModel],
        perception: Perception | None = None,
        demonstrations: dict[str, list[Demonstration]] | None = None,
        gripper: Gripper = ROBOTIQ_2F85,
    ):
        self.perception = perception or Perception()
        self.shapes = ShapeStage(shape_models)
        demos = (
            demonstrations
            if demonstrations is not None
            else bundled_demonstrations(list(shape_models))
        )
        self.grasps = GraspStage(demos, gripper)
        self.placements: list[PlaceDemonstration] | None = None  # loaded on the first place()
        self.user_placements: list[PlaceDemonstration] = []

    def set_user_demonstrations(self, demos: list[Demonstration]) -> None:
        """Replace the user demonstrations (bundled ones stay); one atomic swap, so a predict
        running in a worker sees either the old set or the new one."""
        merged: dict[str, list[Demonstration]] = {}
        for cat, items in self.grasps.demos.items():
            merged[cat] = [d for d in items if d.metadata.get("source") != "user"]
        for d in demos:
            merged.setdefault(d.category, []).append(d)
        self.grasps.demos = merged

    def set_user_placements(self, demos: list[PlaceDemonstration]) -> None:
        """Replace the user placement demonstrations (the bundled ones stay): one swap, as
        :meth:`set_user_demonstrations` does."""
        self.user_placements = list(demos)

    def all_placements(self) -> list[PlaceDemonstration]:
        """The bundled placement demonstrations, then the user's."""
        from .placement import bundled_placements

        if self.placements is None:
            self.placements = bundled_placements()
        return self.placements + self.user_placements

    def place(self, frame: RGBDFrame, request: PlaceRequest) -> PlaceResult:
        """Where ``request.child`` goes on ``request.parent`` in this frame (pipelines/placement)."""
        from .placement import place

        return place(self, frame, request, self.all_placements())

    def predict(self, frame: RGBDFrame, options: PredictOptions | None = None) -> PredictResult:
        opts = options or PredictOptions()
        t0 = time.perf_counter()
        seen = self.perception(frame, opts.classes, opts.max_objects)
        timings = dict(seen.timings_ms)
        timings["perception_ms"] = (time.perf_counter() - t0) * 1000
        t1 = time.perf_counter()
        up = seen.plane.normal if seen.plane is not None else None
        offset = seen.plane.offset if seen.plane is not None else None
        include_mesh = opts.include_mesh and opts.mesh_format != "none"
        objects: list[ObjectResult] = []
        shaped_objects = self.shapes.shape_many(
            seen.objects, up, offset, opts.classes, seed=opts.seed
        )
        timings["shape_ms"] = (time.perf_counter() - t1) * 1000
        t2 = time.perf_counter()
        scene = self._scene_points(frame, up, offset)
        grasp_time = 0.0
        for i, shaped in enumerate(shaped_objects):
            obj = shaped.cloud
            tg = time.perf_counter()
            view = obj.points.mean(0) / np.linalg.norm(obj.points.mean(0))
            others = scene[
                ~_near(scene, obj.points)
            ]  # the object's own observed points are not obstacles
            cands = self.grasps.grasps(shaped, others, up, offset, view)
            grasp_time += time.perf_counter() - tg
            res = shaped_result(shaped, i, include_mesh=include_mesh)
            res.grasps = [
                Grasp(
                    pose=Pose.from_matrix(c.pose),
                    width_m=c.width_m,
                    score=c.score,
                    source=c.source,
                    score_parts={k: round(v, 4) for k, v in c.parts.items()},
                )
                for c in cands
            ]
            if not cands:
                res.no_grasp_reason = self.grasps.no_grasp_reason(shaped, up, view)
            if include_mesh and opts.mesh_format == "glb" and res.mesh is not None:
                res.mesh = _as_glb(res.mesh)
            if opts.include_mask:
                res.mask = MaskRLE.encode(obj.mask)
            objects.append(res)
        timings["grasp_ms"] = grasp_time * 1000
        timings["output_ms"] = (time.perf_counter() - t2 - grasp_time) * 1000
        if frame.camera.extrinsics is not None:
            for res in objects:  # extrinsics were checked rigid with the camera
                res.set_world(frame.camera.extrinsics)
        timings["total_ms"] = (time.perf_counter() - t0) * 1000
        return PredictResult(
            frame_id=frame.frame_id or uuid.uuid4().hex[:12], timings_ms=timings, objects=objects
        )

    def _scene_points(
        self, frame: RGBDFrame, up: np.ndarray | None, offset: float | None
    ) -> np.ndarray:
        """Everything observed above the table, 5 mm voxels (the obstacles for grasps)."""
        depth = frame.depth_m
        pts, _ = backproject(np.where(depth <= 2.5, depth, 0.0), frame.camera)
        if up is not None and offset is not None:
            pts = pts[pts @ up + offset > 0.004]
        if len(pts) == 0:
            return pts
        centres, _ = voxel_downsample(pts, SCENE_VOXEL_M)
        return centres


def _near(points: np.ndarray, obj: np.ndarray, radius: float = 0.006) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    d, _ = cKDTree(obj).query(points, distance_upper_bound=radius)
    return np.isfinite(d)


def _as_glb(mesh: Mesh) -> Mesh:
    import trimesh

    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    buf = io.BytesIO()
    tm.export(buf, file_type="glb")
    return Mesh(glb_base64=base64.b64encode(buf.getvalue()).decode("ascii"))
