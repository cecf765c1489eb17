"""Placement trials in pybullet (the ``sim`` extra), with the protocol of the original work
(METHOD.md §3b): the parent stands fixed on the table, the child is teleported to the predicted
pose and let go. Success: after 2 s the child touches the parent (it did not fall off) and not
the table (a mug that missed the branch and came to rest against the tree's base touches the
tree too: METHOD.md's "A touches B" read alone counted it), a bottle stands within 15 degrees
of upright, and the two do not interpenetrate. The interpenetration
test is the original's flip: turn the pair upside down (here: reverse gravity, the parent
fixed, friction off) and they must come apart; pieces stuck inside one another do not.

Objects collide through convex parts, one connected component at a time
(``simulation.component_parts``, cached: a convex component is its own hull, the others are
V-HACD's); the child's finer (CHILD_PARTS), because at the grasping default the parts close a
mug's handle hole: on 5 held-out procedural mugs, 3 holes were shut entirely and the other two
kept 18% and 51% of the free cells of a probe grid across it (1,000,000 voxels: 45-91%), so a
mug hung right on a branch failed the flip test for a hole the real mesh does not have.
V-HACD's parts stand about a voxel proud of the surface (a tree's branches up to 6 mm thicker
at the default resolution: simulation.component_parts); a tree's base, post and branches are
each convex, and now exact. On the 30 rendered mug-on-tree frames of bench/placement.py
(SYNTHETIC, the same placements, each judged at four 1e-7 m jitters): 20.5 placed on average
with the whole-mesh parts, 19.0 with these; the faithful parts are the judge.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from .models.shape.rotations import matrix_to_quaternion_xyzw
from .simulation import _pb, _quiet, component_parts

# V-HACD settings for the child: voxels and vertices a part (its holes stay open)
CHILD_PARTS = {"resolution": 1_000_000, "hull_vertices": 64}


@dataclass(frozen=True)
class PlaceTrialConfig:
    timestep_s: float = 1 / 240
    solver_iterations: int = 100
    settle_s: float = 2.0  # the original's "touching after about 2 s"
    flip_s: float = 1.0
    flip_separation_m: float = 0.01  # the child moved at least this far away when flipped
    max_tilt_deg: float | None = None  # a bottle in a box: within 15 degrees of upright
    friction: float = 0.6
    density_kg_m3: float = 600.0
    min_mass_kg: float = 0.05
    max_mass_kg: float = 1.0


@dataclass(frozen=True)
class PlaceTrialResult:
    success: bool
    reason: str  # placed | fell off | tilted | interpenetrating | ...
    drop_m: float  # how far the child's centre sank while settling


class PlacementSimulator:
    """Trials of one child mesh on one parent mesh (both in their own frames, z up)."""

    def __init__(
        self,
        child: trimesh.Trimesh,
        parent: trimesh.Trimesh,
        config: PlaceTrialConfig | None = None,
    ):
        self.child, self.parent = child, parent
        self.config = config or PlaceTrialConfig()
        self.child_parts = component_parts(child, **CHILD_PARTS)
        self.parent_parts = component_parts(parent)

    def trial(self, parent_pose: np.ndarray, child_pose: np.ndarray) -> PlaceTrialResult:
        """The parent fixed at ``parent_pose``, the child let go at ``child_pose`` (4x4, world)."""
        pb = _pb()
        with _quiet():
            client = pb.connect(pb.DIRECT)
        try:
            return self._run(
                pb, client, np.asarray(parent_pose, float), np.asarray(child_pose, float)
            )
        finally:
            pb.disconnect(client)

    def _body(
        self, pb: Any, c: int, mesh: trimesh.Trimesh, parts: Any, pose: np.ndarray, mass: float
    ) -> int:
        com = mesh.convex_hull.center_mass if mass > 0 else np.zeros(3)
        shape = pb.createCollisionShape(
            pb.GEOM_MESH,
            fileName=str(parts),
            collisionFramePosition=(-com).tolist(),
            physicsClientId=c,
        )
        origin = pose[:3, :3] @ com + pose[:3, 3]  # the body's origin is its centre of mass
        body = pb.createMultiBody(
            mass, shape, basePosition=origin.tolist(),
            baseOrientation=matrix_to_quaternion_xyzw(pose[:3, :3]).tolist(), physicsClientId=c,
        )  # fmt: skip
        pb.changeDynamics(body, -1, lateralFriction=self.config.friction, physicsClientId=c)
        return body

    def _run(
        self, pb: Any, c: int, parent_pose: np.ndarray, child_pose: np.ndarray
    ) -> PlaceTrialResult:
        cfg = self.config
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.timestep_s,
            numSolverIterations=cfg.solver_iterations,
            physicsClientId=c,
        )
        table_shape = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[1.0, 1.0, 0.05], physicsClientId=c
        )
        table = pb.createMultiBody(0, table_shape, basePosition=[0, 0, -0.05], physicsClientId=c)
        pb.changeDynamics(table, -1, lateralFriction=cfg.friction, physicsClientId=c)
        parent = self._body(pb, c, self.parent, self.parent_parts, parent_pose, 0.0)
        hull = self.child.convex_hull
        volume = self.child.volume if self.child.is_watertight else 0.3 * hull.volume
        mass = float(np.clip(cfg.density_kg_m3 * abs(volume), cfg.min_mass_kg, cfg.max_mass_kg))
        child = self._body(pb, c, self.child, self.child_parts, child_pose, mass)
        start = np.array(pb.getBasePositionAndOrientation(child, physicsClientId=c)[0])
        self._step(pb, c, cfg.settle_s)
        pos, quat = pb.getBasePositionAndOrientation(child, physicsClientId=c)
        drop = float(start[2] - pos[2])
        if not pb.getContactPoints(child, parent, physicsClientId=c):
            return PlaceTrialResult(
                False, "fell off" if pos[2] < start[2] - 0.02 else "not touching", drop
            )
        if pb.getContactPoints(child, table, physicsClientId=c):
            return PlaceTrialResult(False, "on the table", drop)
        if cfg.max_tilt_deg is not None:
            # the child's own up axis (its mesh's z) against the world's: "within 15 degrees
            # of upright" (METHOD.md), not of how it was let go (that read a bottle let go
            # lying, or leaning on a wall, and left so, as upright)
            up = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
            tilt = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
            if tilt > cfg.max_tilt_deg:
                return PlaceTrialResult(False, "tilted", drop)
        # the flip test: gravity reversed, the parent fixed, and no friction: a mug hooked on a
        # branch rising less than the friction angle (31 degrees at 0.6) would stay put
        # otherwise; parts stuck inside one another still do
        settled = np.array(pos)
        for body in (child, parent):
            pb.changeDynamics(body, -1, lateralFriction=0.0, physicsClientId=c)
        pb.setGravity(0, 0, 9.81, physicsClientId=c)
        self._step(pb, c, cfg.flip_s)
        flipped = np.array(pb.getBasePositionAndOrientation(child, physicsClientId=c)[0])
        apart = not pb.getContactPoints(child, parent, physicsClientId=c)
        if not apart or np.linalg.norm(flipped - settled) < cfg.flip_separation_m:
            return PlaceTrialResult(False, "interpenetrating", drop)
        return PlaceTrialResult(True, "placed", drop)

    def _step(self, pb: Any, c: int, seconds: float) -> None:
        for _ in range(max(1, int(seconds / self.config.timestep_s))):
            pb.stepSimulation(physicsClientId=c)
