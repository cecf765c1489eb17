"""Model-free grasps (models/grasping/model_free.py) through the grasp stage: what an object no
category explains gets, from above, from the side and on the rim, and what it must not get."""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from warpgrasp.models.grasping.collision import colliding_points
from warpgrasp.models.grasping.gripper import ROBOTIQ_2F85, points_in_box
from warpgrasp.models.grasping.model_free import leaning, model_free_grasps
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.shape.rotations import random_rotations
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.grasp import GraspStage
from warpgrasp.pipelines.shape import ShapedObject

UP = np.array([0.0, 0.0, 1.0])


def _box(extents, z0=0.0, count=3000, seed=0) -> np.ndarray:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation([0.0, 0.0, z0 + extents[2] / 2])
    return sample_surface(box, count, seed=seed)


def _unknown(points: np.ndarray) -> ShapedObject:
    return ShapedObject(ObjectCloud(points, np.zeros((2, 2), bool), (0, 0, 1, 1)), "unknown", None)


def _open_cup(radius: float, height: float, wall: float = 0.003) -> np.ndarray:
    side = trimesh.creation.annulus(r_min=radius - wall, r_max=radius, height=height)
    side.apply_translation([0.0, 0.0, height / 2])
    floor = trimesh.creation.cylinder(radius=radius, height=wall)
    floor.apply_translation([0.0, 0.0, wall / 2])
    return np.vstack([sample_surface(side, 4000, seed=1), sample_surface(floor, 800, seed=2)])


def test_a_box_gets_grasps_from_above_and_the_side_across_its_narrow_span() -> None:
    pts = _box([0.12, 0.05, 0.08])
    cands = model_free_grasps(pts, UP, ROBOTIQ_2F85)
    families = {f for _, _, f in cands}
    assert {"top", "side"} <= families
    pose, width, family = cands[0]
    assert family == "top" and abs(pose[:3, 0] @ [0.0, 1.0, 0.0]) > 0.99  # across the 5 cm
    assert 0.05 <= width <= 0.065
    assert all(w <= ROBOTIQ_2F85.stroke_m for _, w, _ in cands)
    sides = [p for p, _, f in cands if f == "side"]
    assert all(abs(p[:3, 2] @ UP) < 1e-9 for p in sides)  # horizontal approach
    assert all(p[2, 3] > ROBOTIQ_2F85.pad_width_m / 2 for p in sides)  # fingers above the table


def test_a_few_stray_points_do_not_push_a_graspable_object_over_the_stroke() -> None:
    """A 7 cm box with 20 flying pixels 3 cm off a corner: its full span is over the stroke
    at every yaw, its 2-98 percentile span is not, and every grasp's width is the box's."""
    pts = _box([0.07, 0.07, 0.08])
    stray = np.array([0.065, 0.065, 0.04]) + np.random.default_rng(0).normal(0, 0.002, (20, 3))
    cloud = np.vstack([pts, stray])
    cands = model_free_grasps(cloud, UP, ROBOTIQ_2F85)
    tops = [w for _, w, f in cands if f == "top"]
    assert tops and max(tops) < 0.07 * np.sqrt(2) + 0.011
    got = GraspStage({}).grasps(_unknown(cloud), np.zeros((0, 3)), UP, 0.0)
    assert got and all(g.width_m <= ROBOTIQ_2F85.stroke_m for g in got)


def test_an_open_container_wider_than_the_stroke_is_held_by_its_rim() -> None:
    """An 11 cm cup (3 mm wall): nothing fits across it, so the grasp takes the wall between
    the pads, one finger inside; a closed box as wide gets no grasp at all (the inner finger
    would land on its lid)."""
    cup = _open_cup(0.055, 0.09)
    got = GraspStage({}).grasps(_unknown(cup), np.zeros((0, 3)), UP, 0.0)
    assert got, "a rim grasp"
    best = got[0]
    assert best.source == "geometric.rim"
    assert best.width_m <= ROBOTIQ_2F85.stroke_m
    held = cup[points_in_box(cup, best.pose, ROBOTIQ_2F85.closing_region(best.width_m))]
    radius = np.linalg.norm(held[:, :2], axis=1)
    assert len(held) > 20 and radius.min() > 0.050  # the wall, not the floor
    assert colliding_points(best.pose, ROBOTIQ_2F85, best.width_m, cup) == 0
    closed = _box([0.11, 0.11, 0.09], count=6000)
    assert GraspStage({}).grasps(_unknown(closed), np.zeros((0, 3)), UP, 0.0) == []


def test_a_grasp_on_an_object_standing_on_another_backs_off_its_support() -> None:
    """A 2.5 cm eraser on a 6 cm box as wide: every grasp from above would push the fingertips
    into the box below; the stage backs them off along the approach until they clear it, with
    the pads still on the eraser."""
    eraser = _box([0.10, 0.05, 0.025], z0=0.06, count=2000)
    support = _box([0.14, 0.07, 0.06], count=3000)
    stage = GraspStage({})
    got = stage.grasps(_unknown(eraser), support, UP, 0.0)
    assert got
    backed = [g for g in got if g.parts.get("cleared_mm", 0.0) > 0]
    assert backed, "the fingertips had to back off"
    for g in backed:
        assert colliding_points(g.pose, ROBOTIQ_2F85, g.width_m, support) <= 3
        held = points_in_box(eraser, g.pose, ROBOTIQ_2F85.closing_region(g.width_m)).sum()
        assert held > 20
        assert g.parts["cleared_mm"] <= ROBOTIQ_2F85.pad_depth_m / 2 * 1000 + 1e-6


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-80.0, 80.0))
def test_leaning_turns_a_grasp_about_its_closing_axis_through_its_tcp(
    seed: int, deg: float
) -> None:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = random_rotations(1, rng)[0]
    pose[:3, 3] = rng.normal(size=3)
    out = leaning(pose, deg)
    assert np.allclose(out[:3, 0], pose[:3, 0], atol=1e-12)  # the pads close as before
    assert np.allclose(out[:3, 3], pose[:3, 3], atol=1e-12)  # ... on the same point
    assert np.isclose(out[:3, 2] @ pose[:3, 2], np.cos(np.deg2rad(deg)), atol=1e-12)
    assert np.allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(out[:3, :3]), 1.0)
    assert np.array_equal(out[3], [0.0, 0.0, 0.0, 1.0])


def test_a_low_object_whose_upright_grasps_a_tall_neighbour_blocks_is_taken_leaning() -> None:
    """A 10 x 4 cm eraser lying on a long box, a 22 cm tin beside its middle: every upright
    grasp's palm (15 cm along the closing) is in the tin and every side grasp's in the box, as
    on a real table (tabletop_06). The top grasps leaning along the eraser clear both, with the
    pads across its 4 cm; without the tin the upright grasps come first, as before."""
    eraser = _box([0.10, 0.04, 0.025], z0=0.06, count=2000)
    support = _box([0.30, 0.10, 0.06], count=6000)
    tin = trimesh.creation.cylinder(radius=0.03, height=0.22)
    tin.apply_translation([0.0, 0.085, 0.11])
    scene = np.vstack([support, sample_surface(tin, 6000, seed=3)])
    stage = GraspStage({})
    got = stage.grasps(_unknown(eraser), scene, UP, 0.0)
    assert got, "a leaning grasp"
    for g in got:
        assert g.source == "geometric.leaning"
        lean = np.degrees(np.arccos(-g.pose[:3, 2] @ UP))
        assert 15.0 <= lean <= 55.0
        assert abs(g.pose[:3, 0] @ [0.0, 1.0, 0.0]) > 0.95  # closing across the 4 cm
        assert abs(g.pose[:3, 2] @ [1.0, 0.0, 0.0]) > 0.3  # leaning along the eraser
        assert colliding_points(g.pose, ROBOTIQ_2F85, g.width_m, scene) <= 3
        held = points_in_box(eraser, g.pose, ROBOTIQ_2F85.closing_region(g.width_m)).sum()
        assert held > 20
    alone = stage.grasps(_unknown(eraser), support, UP, 0.0)
    assert alone and alone[0].source != "geometric.leaning"


def test_a_hidden_back_counts_as_deep_as_the_object_is_wide() -> None:
    """A 10 cm canister seen from the side (its near half, no lid in view) spans 5 cm along
    the view: without the view every grasp closes across that false depth; with it none is
    offered, since the canister is wider than the stroke. A box whose top is in view keeps
    its grasp across its real 5 cm depth."""
    rng = np.random.default_rng(0)
    t = rng.uniform(np.pi, 2 * np.pi, 4000)  # the half facing a camera on the -y side
    canister = np.column_stack([0.05 * np.cos(t), 0.05 * np.sin(t), rng.uniform(0, 0.2, 4000)])
    view = np.array([0.0, 1.0, -1.0])  # looking along +y, 45 degrees down
    blind = model_free_grasps(canister, UP, ROBOTIQ_2F85)
    assert blind and min(w for _, w, _ in blind) < 0.065  # across the false depth
    assert model_free_grasps(canister, UP, ROBOTIQ_2F85, view=view) == []
    box = _box([0.12, 0.05, 0.08])  # its top seen whole: the depth is in view
    seen = model_free_grasps(box, UP, ROBOTIQ_2F85, view=view)
    assert seen and seen[0][2] == "top" and seen[0][1] < 0.065


@pytest.mark.slow
def test_an_object_without_grasps_says_why() -> None:
    """Too wide: the message gives the span and the stroke. Blocked: a 5 cm box walled in
    on every side by points as tall as it is."""
    stage = GraspStage({})
    wide = _unknown(_box([0.11, 0.11, 0.09], count=6000))
    assert stage.grasps(wide, np.zeros((0, 3)), UP, 0.0) == []
    reason = stage.no_grasp_reason(wide, UP)
    assert reason.startswith("too wide") and "opens 85 mm" in reason
    span = int(re.search(r"spans at least (\d+) mm", reason).group(1))
    assert 108 <= span <= 125  # 110 mm, a little more where no yaw lines up with a side
    small = _unknown(_box([0.05, 0.05, 0.08]))
    g = np.linspace(-0.15, 0.15, 61)
    xx, yy, zz = np.meshgrid(g, g, np.linspace(0.005, 0.2, 40), indexing="ij")
    around = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    around = around[np.abs(around[:, :2]).max(1) > 0.03]  # everything but the box's own cell
    assert stage.grasps(small, around, UP, 0.0) == []
    assert stage.no_grasp_reason(small, UP).startswith("every grasp within")
