"""The shape stage's yaw sweep (ShapeStage.sweep_yaw): a mug fitted with its handle in the
wrong place, its handle in view, is found again from the other yaws; a category every yaw maps
onto itself is not swept. Real fits on a held-out procedural mug's partial view."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import fit_batch
from warpgrasp.models.shape.rotations import axis_angle
from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines import shape as shape_stage
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.shape import REFINE_FIT, NamingConfig, ShapeStage

UP = np.array([0.0, 0.0, 1.0])
YAW = 40.0  # the mug's true yaw: its handle (+x in its own frame) points 40 degrees from x


def handle_yaw_deg(pose: np.ndarray) -> float:
    """Where a mug fit's handle points about the up axis (the model's handle is along +x)."""
    x = pose[:3, :3] @ np.array([1.0, 0.0, 0.0])
    return float(np.degrees(np.arctan2(x[1], x[0])))


def off_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.fixture(scope="module")
def mug_view() -> ObjectCloud:
    """A held-out mug standing on z = 0 at yaw YAW, seen from its side and above, so its
    handle stands out in profile: 1,500 points with 1 mm noise."""
    mesh = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 4)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    rng = np.random.default_rng(0)
    pts = procedural.partial_view(mesh, 1500, rng, view_dir=np.array([0.0, 1.0, -0.7]))
    turn = axis_angle(UP, np.radians(YAW))
    return ObjectCloud(pts @ turn.T + [0.3, 0.1, 0.0], np.zeros((4, 4), bool), (0, 0, 1, 1))


@pytest.fixture(scope="module")
def stage() -> ShapeStage:
    return ShapeStage({"mug": load_model("mug"), "can": load_model("can")})


def wrong_basin_fit(stage: ShapeStage, cloud: ObjectCloud):
    """A converged fit with the handle half a turn off: the right fit turned about its axis
    and refined (a refinement stays in its basin; that is the failure the sweep mends)."""
    refine = replace(REFINE_FIT, mode="upright")
    fitter = stage.fitters["mug"]
    right = fit_batch([fitter], [cloud.points], UP, replace(refine, coarse_steps=60), None)[0]
    turned = right.pose.copy()
    turned[:3, :3] = axis_angle(UP, np.pi) @ right.pose[:3, :3]
    return fit_batch([fitter], [cloud.points], UP, refine, [replace(right, pose=turned)])[0]


def test_a_mug_fitted_with_its_handle_half_a_turn_off_is_turned_back(stage, mug_view) -> None:
    wrong = wrong_basin_fit(stage, mug_view)
    assert off_deg(handle_yaw_deg(wrong.pose), YAW) > 120.0  # the premise: a wrong basin
    changed = stage.sweep_yaw(
        {0: ("mug", wrong)}, [mug_view], UP, replace(REFINE_FIT, mode="upright")
    )
    assert list(changed) == [0]
    fit = changed[0]
    # measured: 2.8 degrees off (the wrong basin 176), objective 7.0e-6 m² against 13.0e-6,
    # mean observed distance 1.81 mm against 2.21
    assert off_deg(handle_yaw_deg(fit.pose), YAW) < 8.0
    assert fit.loss < 0.75 * wrong.loss
    assert fit.observed_chamfer_m < wrong.observed_chamfer_m


def test_without_the_sweep_the_wrong_basin_stays(mug_view) -> None:
    stage = ShapeStage({"mug": load_model("mug")}, naming=NamingConfig(yaw_sweep=1))
    wrong = wrong_basin_fit(stage, mug_view)
    assert stage.sweep_yaw({0: ("mug", wrong)}, [mug_view], UP, REFINE_FIT) == {}


def test_a_category_every_yaw_maps_onto_itself_is_not_swept(stage, mug_view, monkeypatch) -> None:
    assert stage.fitters["can"].yaw_order == 0 and stage.fitters["mug"].yaw_order == 1
    calls = []
    monkeypatch.setattr(shape_stage, "fit_batch", lambda *a, **k: calls.append(a) or [])
    can_fit = object()  # never read: a can is not swept
    assert stage.sweep_yaw({0: ("can", can_fit)}, [mug_view], UP, REFINE_FIT) == {}  # type: ignore[dict-item]
    assert calls == []


@pytest.fixture(scope="module")
def hidden_handle_view() -> tuple[ObjectCloud, np.ndarray]:
    """A held-out mug (its handle along +x) standing on z = 0, seen from above at about 35
    degrees from the far side, so its body hides its handle: the cloud in a frame with the
    camera at its origin (as clouds are), and the way from the camera to the mug, level."""
    mesh = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 2)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    look = np.array([1.0, 0.4, -0.7])
    pts = procedural.partial_view(mesh, 2000, np.random.default_rng(2), view_dir=look)
    camera = mesh.bounds.mean(0) - look / np.linalg.norm(look) * (
        0.6 + np.linalg.norm(mesh.extents)
    )
    away = mesh.bounds.mean(0) - camera
    away[2] = 0.0
    return ObjectCloud(pts - camera, np.zeros((4, 4), bool), (0, 0, 1, 1)), away


def test_a_hidden_handle_is_turned_straight_away_from_the_camera(stage, hidden_handle_view) -> None:
    """Wherever the fit left an unseen handle, it ends pointing away from the camera (the
    middle of where it can hide), the body fitted as well as before."""
    cloud, away = hidden_handle_view
    away_deg = float(np.degrees(np.arctan2(away[1], away[0])))  # 22 degrees from the handle
    refine = replace(REFINE_FIT, mode="upright")
    fitter = stage.fitters["mug"]
    first = fit_batch([fitter], [cloud.points], UP, replace(refine, coarse_steps=60), None)[0]
    for turn in (-70.0, 70.0):  # fits with the handle elsewhere, none of it on the cloud
        pose = first.pose.copy()
        pose[:3, :3] = axis_angle(UP, np.radians(turn)) @ first.pose[:3, :3]
        off = fit_batch([fitter], [cloud.points], UP, refine, [replace(first, pose=pose)])[0]
        changed = stage.face_hidden_handles({0: ("mug", off)}, [cloud], UP, refine)
        fit = changed[0] if changed else off
        # measured: 1-3 degrees from the way away (the fits given 87 and 132 off), objective
        # 0.90-1.05 times theirs
        assert off_deg(handle_yaw_deg(fit.pose), away_deg) < 8.0, turn
        assert fit.loss <= 1.1 * off.loss
        plain = ShapeStage({"mug": fitter.model}, naming=NamingConfig(hidden_handle_ratio=None))
        assert plain.face_hidden_handles({0: ("mug", off)}, [cloud], UP, refine) == {}


def test_a_handle_in_view_is_left_where_it_was_fitted(stage, mug_view) -> None:
    refine = replace(REFINE_FIT, mode="upright")
    fit = fit_batch(
        [stage.fitters["mug"]], [mug_view.points], UP, replace(refine, coarse_steps=60), None
    )[0]
    assert off_deg(handle_yaw_deg(fit.pose), YAW) < 8.0  # the premise: found in view
    assert stage.face_hidden_handles({0: ("mug", fit)}, [mug_view], UP, refine) == {}


def test_a_fit_made_elsewhere_settles_its_yaw_as_the_shape_stage_does(
    stage, hidden_handle_view
) -> None:
    """A demonstration's fit (a full search, outside shape_many) with its handle unseen ends
    as the predictions' do: pointing away from the camera."""
    cloud, away = hidden_handle_view
    away_deg = float(np.degrees(np.arctan2(away[1], away[0])))
    fit = stage.fitters["mug"].fit(cloud.points, UP)
    settled = stage.settle_yaw("mug", fit, cloud, UP)
    # measured: 2.2 degrees from the way away (the search's own fit 7.6)
    assert off_deg(handle_yaw_deg(settled.pose), away_deg) < 5.0
    assert stage.settle_yaw("can", fit, cloud, UP) is fit  # no handle, no sweep: as it was


def test_the_sweep_takes_no_yaw_that_puts_an_unseen_handle_in_view(stage, mug_view) -> None:
    # the camera is at the cloud frame's origin: a handle turned towards it, where the cloud
    # has none of it, would be in view, so the sweep does not take that yaw; the right fit's
    # handle (seen) and one turned away from the camera (hidden) are yaws it may take
    refine = replace(REFINE_FIT, mode="upright")
    right = fit_batch(
        [stage.fitters["mug"]], [mug_view.points], UP, replace(refine, coarse_steps=60), None
    )[0]
    centre = right.pose[:3, 3]
    to_camera = np.degrees(np.arctan2(-centre[1], -centre[0]))

    def facing(deg: float):
        pose = right.pose.copy()
        pose[:3, :3] = axis_angle(UP, np.radians(deg - handle_yaw_deg(right.pose))) @ pose[:3, :3]
        turned = pose[:3, :3] @ right.pose[:3, :3].T
        completed = (right.completed - centre) @ turned.T + centre
        return replace(right, pose=pose, completed=completed)

    assert not stage._unseen_in_view("mug", right, mug_view.points)
    assert stage._unseen_in_view("mug", facing(to_camera), mug_view.points)
    assert not stage._unseen_in_view("mug", facing(to_camera + 180.0), mug_view.points)
    assert not stage._unseen_in_view("can", facing(to_camera), mug_view.points)  # no handle
