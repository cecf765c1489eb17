"""The result schema, shared by the service, the Python SDK and batch replay (pydantic v2).

Conventions (README "Conventions"): metres, seconds; camera frame is OpenCV optical; poses are
4x4 row-major matrices plus position and quaternion [x, y, z, w].
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .frames import parse_pose
from .models.shape.rotations import matrix_to_quaternion_xyzw


class Pose(BaseModel):
    """A rigid transform: ``matrix`` maps points from the object's (or gripper's) frame to the
    frame the result is expressed in."""

    model_config = ConfigDict(frozen=True)

    matrix: list[list[float]] = Field(description="4x4 row-major homogeneous transform")
    position: list[float] = Field(description="[x, y, z] metres")
    quaternion_xyzw: list[float] = Field(description="unit quaternion [x, y, z, w], w >= 0")

    @field_validator("matrix")
    @classmethod
    def _four_by_four(cls, v: list[list[float]]) -> list[list[float]]:
        if len(v) != 4 or any(len(r) != 4 for r in v):
            raise ValueError("matrix must be 4x4")
        return v

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Pose:
        m = np.asarray(m, dtype=np.float64)
        return cls(
            matrix=m.tolist(),
            position=m[:3, 3].tolist(),
            quaternion_xyzw=matrix_to_quaternion_xyzw(m[:3, :3]).tolist(),
        )

    def as_array(self) -> np.ndarray:
        return np.asarray(self.matrix, dtype=np.float64)


class Mesh(BaseModel):
    vertices: list[list[float]] = Field(default_factory=list, description="(V, 3) metres")
    faces: list[list[int]] = Field(default_factory=list, description="(F, 3) vertex indices")
    glb_base64: str | None = Field(default=None, description="binary glTF, when mesh_format=glb")

    def to_trimesh(self) -> Any:
        """The mesh as a ``trimesh.Trimesh``."""
        import trimesh

        if self.glb_base64 is not None:
            import base64
            import io

            scene = trimesh.load(io.BytesIO(base64.b64decode(self.glb_base64)), file_type="glb")
            return scene.to_mesh() if hasattr(scene, "to_mesh") else scene
        return trimesh.Trimesh(np.asarray(self.vertices), np.asarray(self.faces), process=False)


class FitInfo(BaseModel):
    loss: float = Field(description="final shape-warping objective, m²")
    model: str = Field(description="category model that was fitted")
    mode: str = Field(description="so3 | hemisphere | upright")
    observed_chamfer_mm: float = Field(
        description="mean distance observed points -> fitted surface"
    )
    seconds: float


class MaskRLE(BaseModel):
    """COCO uncompressed run-length encoding: column-major runs, starting with background."""

    size: list[int] = Field(description="[height, width]")
    counts: list[int]

    @classmethod
    def encode(cls, mask: np.ndarray) -> MaskRLE:
        flat = np.asarray(mask, dtype=bool).ravel(order="F")
        change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
        bounds = np.concatenate([[0], change, [flat.size]])
        counts = np.diff(bounds).tolist()
        if flat.size and flat[0]:
            counts = [0, *counts]
        return cls(size=[int(mask.shape[0]), int(mask.shape[1])], counts=[int(c) for c in counts])

    def decode(self) -> np.ndarray:
        h, w = self.size
        vals = np.zeros(len(self.counts), dtype=bool)
        vals[1::2] = True
        flat = np.repeat(vals, self.counts)
        if flat.size != h * w:
            raise ValueError(f"RLE counts sum to {flat.size}, expected {h * w}")
        return flat.reshape((h, w), order="F")


class Grasp(BaseModel):
    pose: Pose = Field(description="grasp frame: origin at the TCP, +z approach, +x closing")
    pose_world: Pose | None = Field(
        default=None, description="the same in the world frame (with extrinsics)"
    )
    width_m: float
    score: float
    source: str = Field(description="demonstration name, or 'geometric' for the fallback")
    score_parts: dict[str, float] = Field(
        default_factory=dict, description="what the score is made of"
    )


class ObjectResult(BaseModel):
    id: int
    label: str
    score: float
    box_xyxy: list[float] | None = Field(default=None, description="pixel box [x0, y0, x1, y1]")
    num_points: int
    pose: Pose = Field(description="object frame -> camera frame")
    pose_world: Pose | None = Field(
        default=None, description="object frame -> world frame (with extrinsics)"
    )
    scale: list[float] = Field(
        description="per-axis scale of the category model; for unknown objects the box's extents"
    )
    latent: list[float] = Field(description="shape latent (empty for unknown objects)")
    fit: FitInfo
    mask: MaskRLE | None = None
    mesh: Mesh | None = Field(default=None, description="in the camera frame")
    grasps: list[Grasp] = Field(default_factory=list)
    no_grasp_reason: str | None = Field(
        default=None,
        description="why no grasp is offered, when none is: too wide for the gripper, or "
        "every grasp within its stroke blocked by the table or a neighbour",
    )

    def mesh_trimesh(self, camera_to_world: Any = None) -> Any:
        """The completed mesh as a ``trimesh.Trimesh``, in the camera frame, or in the world
        frame of a (4, 4) ``camera_to_world``."""
        if self.mesh is None:
            raise ValueError(f"object {self.id} has no mesh (request include_mesh=true)")
        mesh = self.mesh.to_trimesh()
        if camera_to_world is not None:
            mesh.apply_transform(_rigid(camera_to_world))
        return mesh

    def grasp_matrices(self, world: bool = False) -> np.ndarray:
        """Grasps as an (G, 4, 4) array, best (highest score) first, ties in list order;
        ``world``: their ``pose_world``."""
        grasps = sorted(self.grasps, key=lambda g: -g.score)
        if not world:
            poses = [g.pose for g in grasps]
        elif any(g.pose_world is None for g in grasps):
            raise ValueError(
                f"object {self.id} has no world poses: send camera extrinsics with the frame, "
                "or call PredictResult.to_world(camera_to_world)"
            )
        else:
            poses = [g.pose_world for g in grasps if g.pose_world is not None]
        return np.asarray([p.matrix for p in poses], dtype=np.float64).reshape(-1, 4, 4)

    def set_world(self, camera_to_world: np.ndarray) -> None:
        """Fill ``pose_world`` on this object and its grasps from a checked (4, 4) transform."""
        self.pose_world = Pose.from_matrix(camera_to_world @ self.pose.as_array())
        for g in self.grasps:
            g.pose_world = Pose.from_matrix(camera_to_world @ g.pose.as_array())


class PredictOptions(BaseModel):
    """The ``options`` form field of ``POST /predict`` (all optional)."""

    model_config = ConfigDict(extra="forbid")

    classes: list[str] | None = Field(
        default=None, description="names to look for (open vocabulary with a detector)"
    )
    max_objects: int | None = Field(default=None, ge=1, le=100)
    include_mesh: bool = True
    mesh_format: str = Field(default="json", pattern="^(json|glb|none)$")
    include_mask: bool = False
    seed: int = Field(default=0, ge=0, le=2**31 - 1)

    @field_validator("classes")
    @classmethod
    def _names(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        if len(v) > 100:
            raise ValueError("at most 100 classes")
        out = [c.strip() for c in v]
        if any(not c or len(c) > 100 for c in out):
            raise ValueError("class names must be 1..100 characters")
        return out


class PredictResult(BaseModel):
    frame_id: str
    timings_ms: dict[str, float] = Field(default_factory=dict)
    objects: list[ObjectResult] = Field(default_factory=list)

    def to_world(self, camera_to_world: Any) -> PredictResult:
        """A copy with ``pose_world`` on every object and grasp, for a camera->world (4, 4)
        rigid transform known on the robot's side (a camera on an arm moves between frames;
        the server fills these itself when the frame's camera JSON carries ``extrinsics``)."""
        ext = _rigid(camera_to_world)
        out = self.model_copy(deep=True)
        for obj in out.objects:
            obj.set_world(ext)
        return out


def _rigid(value: Any) -> np.ndarray:
    return parse_pose(value, "camera_to_world")


class PlaceRequest(BaseModel):
    """The ``request`` form field of ``POST /v1/place``: which child goes on which parent."""

    model_config = ConfigDict(extra="forbid")

    child: str = Field(
        description="the child's category or a synonym (mug, bowl, bottle)",
        min_length=1,
        max_length=100,
    )
    parent: str = Field(
        description="the parent's category (mug_tree, mug, open_box)", min_length=1, max_length=100
    )
    child_id: int | None = Field(
        default=None, ge=0, description="pick this object of the frame as the child"
    )
    parent_id: int | None = Field(default=None, ge=0, description="pick this object as the parent")
    demonstration: str | None = Field(
        default=None, max_length=200, description="a placement demonstration by name"
    )
    refine: bool = Field(
        default=True, description="take the child out of the parent where the fits overlap"
    )
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class PlaceResult(BaseModel):
    """Where the child goes, in the frame the objects are in (camera, and world with extrinsics).

    The gripper's place pose is ``motion · grasp``: target · child⁻¹ · grasp."""

    frame_id: str
    child: ObjectResult
    parent: ObjectResult
    demonstration: str
    target_pose: Pose = Field(description="the child's object frame at the placement -> camera")
    target_pose_world: Pose | None = None
    relative_pose: Pose = Field(description="the child's target in the parent's object frame")
    motion: Pose = Field(
        description="target · current⁻¹: the rigid motion of the child, camera frame"
    )
    grasp: Grasp | None = Field(
        default=None, description="the pick grasp used (one that leaves the placement free)"
    )
    place_pose: Pose | None = Field(default=None, description="the gripper at the placement")
    place_pose_world: Pose | None = None
    pre_place_pose: Pose | None = Field(
        default=None, description="the gripper where the last motion starts"
    )
    pre_place_pose_world: Pose | None = None
    no_grasp_reason: str | None = None
    score: float = Field(description="how sure: the fits' scores and the transfer's residual")
    residual_m: float = Field(description="RMS of the transfer's Kabsch fit")
    refined_m: float = Field(
        description="how far the refinement moved the child (a child put on the parent's"
        " axis is let go 1 cm above where the fitted shapes touch)"
    )
    penetration_m: float = Field(description="deepest overlap of the fitted shapes at the target")
    timings_ms: dict[str, float] = Field(default_factory=dict)
