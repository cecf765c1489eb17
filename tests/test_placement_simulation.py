"""The placement trial's verdicts in pybullet: a bottle stood in a box is placed, one let go
beside it touches nothing, one laid down in it, or leaning on its wall, is tilted; a mug hung
on a branch hangs, one beside it falls off, one against the tree's base is on the table."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

pytest.importorskip("pybullet", reason="pybullet is the sim extra: pip install 'warpgrasp[sim]'")

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.rotations import axis_angle
from warpgrasp.placement_simulation import PlacementSimulator, PlaceTrialConfig

pytestmark = pytest.mark.slow


def _pose(rotation: np.ndarray, position) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def test_bottle_in_a_box_verdicts() -> None:
    bottle = procedural.generate("bottle", procedural.HELD_OUT_SEED_START)
    box = procedural.generate("open_box", procedural.HELD_OUT_SEED_START)
    sim = PlacementSimulator(bottle, box, PlaceTrialConfig(max_tilt_deg=15.0))
    box_pose = _pose(np.eye(3), [0.0, 0.0, -box.bounds[0, 2]])
    floor = box.vertices[np.linalg.norm(box.vertices[:, :2], axis=1) < 0.03][:, 2].max()
    standing_z = box_pose[2, 3] + floor - bottle.bounds[0, 2] + 0.002
    placed = sim.trial(box_pose, _pose(np.eye(3), [0.0, 0.0, standing_z]))
    assert placed.success and placed.reason == "placed", placed
    beside = sim.trial(box_pose, _pose(np.eye(3), [0.5, 0.0, -bottle.bounds[0, 2] + 0.002]))
    assert not beside.success and beside.reason == "not touching", beside
    lying = axis_angle([1.0, 0.0, 0.0], np.pi / 2)
    radius = float(bottle.extents[0]) / 2
    laid = sim.trial(box_pose, _pose(lying, [0.0, 0.0, box_pose[2, 3] + floor + radius + 0.003]))
    assert not laid.success and laid.reason == "tilted", laid
    # upright is the bottle's own axis against the world's, not how it was let go: leaning
    # 20 degrees along the box's length it rights itself; across it, on the wall, it stays
    for axis, verdict in (([0.0, 1.0, 0.0], "placed"), ([1.0, 0.0, 0.0], "tilted")):
        lean = axis_angle(axis, np.radians(20.0))
        lowest = float((bottle.vertices @ lean.T)[:, 2].min())
        out = sim.trial(box_pose, _pose(lean, [0.0, 0.0, box_pose[2, 3] + floor - lowest + 0.002]))
        assert out.reason == verdict, (axis, out)


def test_a_mug_hung_by_its_handle_on_a_branch_hangs() -> None:
    """The simulated mug keeps its handle's hole: at the grasping default V-HACD shut this
    mug's hole entirely, and a mug hung right on a branch failed as interpenetrating."""
    from warpgrasp.models.zoo.place_demos import _hole

    mug = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 3)
    rise = np.radians(20.0)
    d = np.array([np.cos(rise), 0.0, np.sin(rise)])  # the branch, rising from the post
    root = np.array([0.0, 0.0, 0.25])
    tree = trimesh.util.concatenate(
        [
            trimesh.creation.cylinder(0.07, 0.015, transform=_pose(np.eye(3), [0, 0, 0.0075])),
            trimesh.creation.cylinder(0.012, 0.3, transform=_pose(np.eye(3), [0, 0, 0.15])),
            trimesh.creation.cylinder(0.0045, segment=[root, root + 0.1 * d]),
        ]
    )
    sim = PlacementSimulator(mug, tree)
    up = np.cross(np.cross(d, [0.0, 0.0, 1.0]), d)
    up /= np.linalg.norm(up)
    rot = np.column_stack([up, d, np.cross(up, d)])  # the handle up, the hole along the branch
    hole = _hole(np.asarray(trimesh.sample.sample_surface(mug, 20000, seed=0)[0]))
    hung = sim.trial(np.eye(4), _pose(rot, root + 0.06 * d - rot @ hole))
    assert hung.success and hung.reason == "placed", hung
    beside = sim.trial(np.eye(4), _pose(rot, root + 0.06 * d - rot @ hole + [0.0, 0.04, 0.0]))
    assert not beside.success and beside.reason == "fell off", beside


def test_a_mug_fallen_against_the_tree_is_on_the_table() -> None:
    """A mug that missed the branch and stands on the table against the tree's base touches
    the tree after the settling: not a placement (the bench counted 3 of 8 such rendered
    trials as placed before the table was checked)."""
    mug = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 3)
    tree = trimesh.util.concatenate(
        [
            trimesh.creation.cylinder(0.07, 0.015, transform=_pose(np.eye(3), [0, 0, 0.0075])),
            trimesh.creation.cylinder(0.012, 0.3, transform=_pose(np.eye(3), [0, 0, 0.15])),
        ]
    )
    sim = PlacementSimulator(mug, tree)
    body = float(np.abs(mug.vertices[:, 1]).max())  # the handle points along x
    against = _pose(np.eye(3), [0.0, 0.07 + body + 0.001, -mug.bounds[0, 2] + 0.002])
    out = sim.trial(np.eye(4), against)
    assert not out.success and out.reason == "on the table", out
