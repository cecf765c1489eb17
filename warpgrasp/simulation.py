"""Closed-loop grasp trials in pybullet (the ``sim`` extra): a floating parallel-jaw gripper
with the Robotiq 2F-85's geometry executes one grasp on objects resting on a table, closes with
a bounded force, lifts 10 cm and holds 2 s. Success: the object stays in the gripper (both pads
on it, off the table, not moving in the hold).

Objects collide through a convex decomposition of their mesh (pybullet's V-HACD, cached per
mesh), since pybullet moves only convex pieces; the table and the gripper are boxes. Every trial
starts from a fresh world, so trials are independent and repeatable.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .models.grasping.gripper import ROBOTIQ_2F85, Gripper
from .models.shape.rotations import matrix_to_quaternion_xyzw

CACHE = Path(os.environ.get("WARPGRASP_CACHE", Path.home() / ".cache" / "warpgrasp")) / "vhacd"


@dataclass(frozen=True)
class TrialConfig:
    timestep_s: float = 1 / 240
    # Bullet's default of 50 iterations leaves friction unconverged: a plate held by its rim
    # creeps round the pads (measured 1.6-2 cm in a 2 s hold; under 2 mm with 200)
    solver_iterations: int = 200
    settle_s: float = 0.3
    approach_m: float = 0.10  # start this far back along the approach axis
    approach_s: float = 0.6
    close_s: float = 0.6
    lift_m: float = 0.10
    lift_s: float = 1.0
    hold_s: float = 2.0
    grip_force_n: float = 60.0  # per finger; the 2F-85 closes with 20-235 N
    finger_speed_m_s: float = 0.15
    friction: float = 0.8  # objects on the table and each other
    pad_friction: float = 1.0  # rubber pads on plastic, ceramic, cardboard
    # Torsional friction of a pad's contact patch, as an effective radius (m): about a third
    # of the 2F-85 pad's 11 mm half width, so a rim grasp needs a real grip.
    pad_spinning_friction_m: float = 0.004
    # Bullet applies spinning friction only where the contact's rolling friction is non-zero
    # (bullet3 PR #4205); a pad's small rolling resistance (rubber) switches it on.
    pad_rolling_friction_m: float = 0.0005
    # Mass from the mesh volume at the density of water: a full bottle or can weighs what it
    # should, a plate or mug what its walls do; clipped to what a 2F-85 task would lift.
    density_kg_m3: float = 1000.0
    min_mass_kg: float = 0.03
    max_mass_kg: float = 0.6
    arm_force_n: float = 400.0  # how hard the floating base follows its target
    # success: the object left the table (its centre rose at least this much) and moved at
    # most this far during the hold (slipping out of the pads moves it further)
    min_rise_m: float = 0.025
    max_hold_motion_m: float = 0.01


@dataclass(frozen=True)
class TrialResult:
    success: bool
    reason: str  # held | dropped | slipped | collided at start | ...
    lifted_m: float  # how far the object rose


def _pb() -> Any:
    try:
        import pybullet
    except ImportError as exc:
        raise RuntimeError(
            "pybullet is not installed: pip install 'warpgrasp[sim]' (builds from source, ~2 min)"
        ) from exc
    return pybullet


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """pybullet and V-HACD print from C to stdout; keep them off the benchmark's output."""
    fd = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


VHACD_RESOLUTION = 100_000  # voxels: enough for grasping (an object's outside is what a pad meets)
VHACD_HULL_VERTICES = 32  # at most this many vertices a convex part


def _content_key(mesh: trimesh.Trimesh) -> str:
    """A mesh's cache key: a hash of its vertices and faces."""
    return hashlib.sha1(
        np.ascontiguousarray(mesh.vertices, np.float64).tobytes()
        + np.ascontiguousarray(mesh.faces, np.int64).tobytes()
    ).hexdigest()[:16]


def convex_parts(
    mesh: trimesh.Trimesh,
    resolution: int = VHACD_RESOLUTION,
    hull_vertices: int = VHACD_HULL_VERTICES,
) -> Path:
    """A V-HACD decomposition of ``mesh`` as an .obj of convex parts, cached by content and
    settings (``resolution`` in voxels: finer keeps holes open, at about 20 s a mug for
    1,000,000)."""
    key = _content_key(mesh)
    out = CACHE / f"{key}-{resolution}-{hull_vertices}.obj"
    if out.is_file():
        return out
    CACHE.mkdir(parents=True, exist_ok=True)
    pb = _pb()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in.obj"
        mesh.export(src)
        part = Path(tmp) / "out.obj"
        with _quiet():
            client = pb.connect(pb.DIRECT)
            pb.vhacd(
                str(src), str(part), str(Path(tmp) / "log.txt"), resolution=resolution,
                maxNumVerticesPerCH=hull_vertices, physicsClientId=client,
            )  # fmt: skip
            pb.disconnect(client)
        part.replace(out)
    return out


# a component whose volume is at least this share of its convex hull's is convex (a cylinder,
# a straight tube, a box: float error aside, all of it), and is its own hull
CONVEX_VOLUME_SHARE = 0.995


def component_parts(
    mesh: trimesh.Trimesh,
    resolution: int = VHACD_RESOLUTION,
    hull_vertices: int = VHACD_HULL_VERTICES,
) -> Path:
    """Convex parts of ``mesh`` as ``convex_parts`` writes them, one connected component at a
    time: a convex component is its own hull, exactly; each other one is decomposed alone by
    V-HACD (at ``resolution``, ``hull_vertices``), and a mesh of one non-convex piece is
    ``convex_parts``'s whole. Cached by content and settings.

    Why: V-HACD works on voxels, and its parts stand about a voxel proud of the surface: on
    the first 12 distinct trees of bench/placement.py's rendered mug-on-tree trials, their
    vertices reached up to 2.6-3.3 mm past the mesh (per tree) and the parts held 1.19-1.34
    times its volume: a 7-11 mm branch up to 6 mm thicker, where a mug's handle has a few
    millimetres to spare. A tree is a base, a post and straight branches, each convex: exact
    here. Apart, no part spans two components either.
    """
    key = _content_key(mesh)
    out = CACHE / f"{key}-components-{resolution}-{hull_vertices}.obj"
    if out.is_file():
        return out
    components = mesh.split(only_watertight=False)
    convex = [_convex(c) for c in components]
    if len(components) <= 1 and not any(convex):
        return convex_parts(mesh, resolution, hull_vertices)  # one piece: V-HACD's, as cached
    hulls: list[np.ndarray] = []  # each part's vertices (V, 3)
    for component, is_convex in zip(components, convex, strict=True):
        if is_convex:
            hulls.append(np.asarray(component.convex_hull.vertices))  # cached by _convex
        else:
            hulls += read_parts(convex_parts(component, resolution, hull_vertices))
    lines, base = [], 1
    for k, vertices in enumerate(hulls):
        part = trimesh.convex.convex_hull(vertices)
        lines.append(f"o part_{k}")
        lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in part.vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in part.faces]
        base += len(part.vertices)
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out)  # never a half-written file under the cache's name
    return out


def _convex(mesh: trimesh.Trimesh) -> bool:
    return bool(mesh.is_watertight and mesh.volume >= CONVEX_VOLUME_SHARE * mesh.convex_hull.volume)


def read_parts(path: Path) -> list[np.ndarray]:
    """The vertices (V, 3) of each part (``o`` object) of a convex-parts .obj."""
    parts: list[list[list[float]]] = []
    for line in Path(path).read_text().splitlines():
        if line.startswith("o "):
            parts.append([])
        elif line.startswith("v ") and parts:
            parts[-1].append([float(x) for x in line.split()[1:4]])
    return [np.array(p) for p in parts if len(p) >= 4]


class GraspSimulator:
    """Trials on one scene: ``meshes`` in the world frame (z up), resting on the table z = 0."""

    def __init__(
        self,
        meshes: list[trimesh.Trimesh],
        gripper: Gripper = ROBOTIQ_2F85,
        config: TrialConfig | None = None,
    ):
        self.meshes = meshes
        self.gripper = gripper
        self.config = config or TrialConfig()
        self.parts = [convex_parts(m) for m in meshes]

    def trial(self, target: int, grasp_pose: np.ndarray, width_m: float) -> TrialResult:
        """Execute one grasp (4x4 grasp frame in the world: +z approach, +x closing) on object
        ``target``; the other objects are there as obstacles."""
        pb = _pb()
        with _quiet():
            client = pb.connect(pb.DIRECT)
        try:
            return self._run(pb, client, target, np.asarray(grasp_pose, float), width_m)
        finally:
            pb.disconnect(client)

    # --- the world --------------------------------------------------------------------------
    def _run(self, pb: Any, c: int, target: int, pose: np.ndarray, width: float) -> TrialResult:
        cfg, g = self.config, self.gripper
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.timestep_s, numSolverIterations=cfg.solver_iterations,
            physicsClientId=c,
        )  # fmt: skip
        table_shape = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[1.0, 1.0, 0.05], physicsClientId=c
        )
        table = pb.createMultiBody(0, table_shape, basePosition=[0, 0, -0.05], physicsClientId=c)
        pb.changeDynamics(table, -1, lateralFriction=cfg.friction, physicsClientId=c)
        bodies = []
        for mesh, parts in zip(self.meshes, self.parts, strict=True):
            hull = mesh.convex_hull
            com = hull.center_mass  # the body's origin; the parts are in world coordinates
            shape = pb.createCollisionShape(
                pb.GEOM_MESH, fileName=str(parts), collisionFramePosition=(-com).tolist(),
                physicsClientId=c,
            )  # fmt: skip
            volume = mesh.volume if mesh.is_watertight else 0.3 * hull.volume
            mass = float(np.clip(cfg.density_kg_m3 * volume, cfg.min_mass_kg, cfg.max_mass_kg))
            body = pb.createMultiBody(
                mass, shape, basePosition=[*com[:2], com[2] + 0.001], physicsClientId=c
            )
            # Bullet multiplies the two bodies' coefficients of a contact: the object's spinning
            # and rolling friction of 1 leave the pad's as they are (the table has none).
            pb.changeDynamics(
                body, -1, lateralFriction=cfg.friction, spinningFriction=1.0, rollingFriction=1.0,
                physicsClientId=c,
            )  # fmt: skip
            bodies.append(body)
        obj = bodies[target]
        self._step(pb, c, cfg.settle_s)
        start_z = pb.getBasePositionAndOrientation(obj, physicsClientId=c)[0][2]

        opening = min(g.stroke_m, width + 0.02)
        back = pose.copy()
        back[:3, 3] -= pose[:3, 2] * cfg.approach_m
        hand, base_c = self._gripper(pb, c, back, opening)
        if self._touching(pb, c, hand, [table, *bodies]):
            return TrialResult(False, "collided at start", 0.0)
        # approach along +z of the grasp frame
        self._move(pb, c, base_c, back, pose, cfg.approach_s)
        # close with a bounded force
        for j in (0, 1):
            pb.setJointMotorControl2(
                hand, j, pb.POSITION_CONTROL, targetPosition=g.stroke_m / 2,
                force=cfg.grip_force_n, maxVelocity=cfg.finger_speed_m_s, physicsClientId=c,
            )  # fmt: skip
        self._step(pb, c, cfg.close_s)
        lifted = pose.copy()
        lifted[2, 3] += cfg.lift_m
        self._move(pb, c, base_c, pose, lifted, cfg.lift_s)
        hold_start = np.array(pb.getBasePositionAndOrientation(obj, physicsClientId=c)[0])
        self._step(pb, c, cfg.hold_s)
        end = np.array(pb.getBasePositionAndOrientation(obj, physicsClientId=c)[0])
        rise = float(end[2] - start_z)
        held = bool(
            pb.getContactPoints(hand, obj, 0, -1, physicsClientId=c)
            and pb.getContactPoints(hand, obj, 1, -1, physicsClientId=c)
        )
        # "Stays in the gripper": both pads on it, off the table, and still during the hold.
        # Not "its centre rose with the gripper": an object held off-centre (a plate by its
        # rim) swings about the pads and its centre rises less than the hand.
        off_table = not pb.getContactPoints(obj, table, physicsClientId=c)
        still = float(np.linalg.norm(end - hold_start)) <= cfg.max_hold_motion_m
        if rise < 0.01:
            return TrialResult(False, "dropped", rise)
        if held and off_table and still and rise >= cfg.min_rise_m:
            return TrialResult(True, "held", rise)
        if not held:
            return TrialResult(False, "not between the fingers", rise)
        return TrialResult(False, "slipped", rise)

    def _gripper(self, pb: Any, c: int, pose: np.ndarray, opening: float) -> tuple[int, int]:
        """Palm (the base, in the grasp frame: TCP at the origin) and two prismatic fingers;
        joint q = how far a finger has moved in from fully open (0 .. stroke/2)."""
        g = self.gripper
        boxes = g.boxes(g.stroke_m)  # fully open; the joints set the opening
        palm = boxes["palm"]
        palm_shape = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=palm.half.tolist(), collisionFramePosition=palm.centre.tolist(),
            physicsClientId=c,
        )  # fmt: skip
        finger_shapes, finger_pos = [], []
        for name in ("finger_left", "finger_right"):
            b = boxes[name]
            finger_shapes.append(
                pb.createCollisionShape(
                    pb.GEOM_BOX,
                    halfExtents=b.half.tolist(),
                    collisionFramePosition=[0.0, 0.0, float(b.centre[2])],
                    physicsClientId=c,
                )
            )
            finger_pos.append([float(b.centre[0]), 0.0, 0.0])
        quat = matrix_to_quaternion_xyzw(pose[:3, :3]).tolist()
        hand = pb.createMultiBody(
            baseMass=0.8,
            baseCollisionShapeIndex=palm_shape,
            basePosition=pose[:3, 3].tolist(),
            baseOrientation=quat,
            linkMasses=[0.05, 0.05],
            linkCollisionShapeIndices=finger_shapes,
            linkVisualShapeIndices=[-1, -1],
            linkPositions=finger_pos,
            linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2,
            linkJointAxis=[[1, 0, 0], [-1, 0, 0]],  # both close towards x = 0
            physicsClientId=c,
        )
        q0 = (g.stroke_m - opening) / 2
        for j in (0, 1):
            pb.resetJointState(hand, j, q0, physicsClientId=c)
            pb.setJointMotorControl2(
                hand, j, pb.POSITION_CONTROL, targetPosition=q0, force=self.config.grip_force_n,
                physicsClientId=c,
            )  # fmt: skip
            pb.changeDynamics(
                hand, j, lateralFriction=self.config.pad_friction,
                spinningFriction=self.config.pad_spinning_friction_m,
                rollingFriction=self.config.pad_rolling_friction_m, physicsClientId=c,
            )  # fmt: skip
        pb.setCollisionFilterPair(hand, hand, 0, 1, 0, physicsClientId=c)
        # The 2F-85's fingers are coupled by its linkage: they move together and centre what
        # they hold. Two free prismatic joints let a held bottle push both aside (measured: it
        # slid 3.4 cm in a 2 s hold). Ratio -1 keeps the two joints' positions equal.
        gear = pb.createConstraint(
            hand, 0, hand, 1, pb.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c
        )
        pb.changeConstraint(gear, gearRatio=-1, maxForce=1000.0, erp=0.5, physicsClientId=c)
        # childFrameOrientation by keyword: the 9th positional argument is the *parent* frame's
        # orientation, which holds the hand at the inverse rotation (the same only for 180°)
        base_c = pb.createConstraint(
            hand, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pose[:3, 3].tolist(),
            childFrameOrientation=quat, physicsClientId=c,
        )  # fmt: skip
        pb.changeConstraint(base_c, maxForce=self.config.arm_force_n, physicsClientId=c)
        return hand, base_c

    def _move(
        self, pb: Any, c: int, constraint: int, a: np.ndarray, b: np.ndarray, seconds: float
    ) -> None:
        """Drive the floating base in a straight line from a's position to b's; the rotation
        stays the one the constraint was made with."""
        steps = max(1, int(seconds / self.config.timestep_s))
        for i in range(1, steps + 1):
            p = a[:3, 3] + (b[:3, 3] - a[:3, 3]) * (i / steps)
            pb.changeConstraint(
                constraint, p.tolist(), maxForce=self.config.arm_force_n, physicsClientId=c
            )
            pb.stepSimulation(physicsClientId=c)

    def _step(self, pb: Any, c: int, seconds: float) -> None:
        for _ in range(max(1, int(seconds / self.config.timestep_s))):
            pb.stepSimulation(physicsClientId=c)

    @staticmethod
    def _touching(pb: Any, c: int, hand: int, others: list[int]) -> bool:
        pb.performCollisionDetection(physicsClientId=c)
        return any(pb.getContactPoints(hand, o, physicsClientId=c) for o in others)
