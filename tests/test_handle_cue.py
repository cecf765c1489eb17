"""The handle cue of the naming (evidence.handle_points / handle_seen, ShapeStage's handleless
twin): a mug is named a mug where its fitted handle lies on observed points; a cup, which a
mug model explains as well with its handle put out of sight, is a cup. Real fits on held-out
procedural meshes' partial views."""

from __future__ import annotations

import numpy as np
import pytest

from warpgrasp.models.shape import procedural
from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.evidence import handle_points, handle_seen
from warpgrasp.pipelines.shape import NamingConfig, ShapeStage

UP = np.array([0.0, 0.0, 1.0])


def test_the_bundled_mugs_handle_points_stand_out_along_x() -> None:
    model = load_model("mug")
    handle = handle_points(model)
    mean = model.canonical_points + model.pca_mean.reshape(-1, 3)
    # measured: 649 of 11,044 points, 46-67 mm out along +x, the body's radius 42 mm
    assert 300 < len(handle) < 1500
    assert (mean[handle, 0] > 0.044).all()
    assert len(handle_points(load_model("can"))) < 0.01 * load_model("can").num_points


def view(category: str, seed: int, from_handle_side: bool) -> tuple[ObjectCloud, float]:
    """A held-out instance standing on the table (its +x, a mug's handle, along x), seen from
    above at about 35 degrees from the handle's side or from the far side: the cloud in a
    frame with the camera at its origin (as clouds are) and z up, and the table's offset d
    (the plane z + d = 0: the camera's height)."""
    mesh = procedural.generate(category, procedural.HELD_OUT_SEED_START + seed)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    look = np.array([-1.0, 0.3, -0.7]) if from_handle_side else np.array([1.0, 0.3, -0.7])
    pts = procedural.partial_view(mesh, 3000, np.random.default_rng(seed), view_dir=look)
    # partial_view's camera: set back along the view direction from the mesh's centre
    back = 0.6 + np.linalg.norm(mesh.extents)
    camera = mesh.bounds.mean(0) - look / np.linalg.norm(look) * back
    return ObjectCloud(pts - camera, np.zeros((4, 4), bool), (0, 0, 1, 1)), float(camera[2])


@pytest.fixture(scope="module")
def stage() -> ShapeStage:
    return ShapeStage({c: load_model(c) for c in ("mug", "cup", "can", "bowl")})


def test_a_mug_with_its_handle_in_view_is_a_mug(stage) -> None:
    front, d = view("mug", 2, from_handle_side=True)
    (named,) = stage.shape_many([front], UP, d)
    assert named.label == "mug" and named.fit is not None
    # measured: 0.58 of the fitted handle's points within 4 mm of the cloud
    assert (
        handle_seen(named.fit.completed, handle_points(stage.fitters["mug"].model), front.points)
        > 0.3
    )


@pytest.mark.parametrize("seed", [1, 2, 6])
def test_a_cup_seen_whole_is_a_cup(stage, seed: int) -> None:
    cloud, d = view("cup", seed, from_handle_side=True)
    assert stage.shape_many([cloud], UP, d)[0].label == "cup"


def test_without_the_cue_a_cup_is_a_mug_with_its_handle_out_of_sight(stage) -> None:
    plain = ShapeStage(
        {c: f.model for c, f in stage.fitters.items()}, naming=NamingConfig(handleless_ratio=None)
    )
    cloud, d = view("cup", 6, from_handle_side=True)
    assert plain.shape_many([cloud], UP, d)[0].label == "mug"
