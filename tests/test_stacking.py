"""Objects standing on objects, split where the proposals left them as one region: rendered
scenes of a can on a box (split, each part matching its object) and of single objects of every
bundled shape (never split)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warpgrasp.pipelines.segmentation.stacking import split_stacked
from warpgrasp.pipelines.segmentation.support import find_work_surface
from warpgrasp.pipelines.segmentation.surface import organised_points
from warpgrasp.pipelines.tabletop import TabletopConfig
from warpgrasp.synthetic import D435_640, SceneObject, make_object, orbit_camera, render


def _on(mesh: trimesh.Trimesh, category: str, z: float = 0.0) -> SceneObject:
    m = mesh.copy()
    m.apply_translation([0.0, 0.0, z - m.bounds[0, 2]])
    return SceneObject(category, m, np.eye(4))


def _split_as_one_region(objects: list[SceneObject], azimuth_deg: float):
    """Render the objects, take all of them as one region, split it: (labels, truth)."""
    pose = orbit_camera(np.zeros(2), 0.7, 50.0, np.radians(azimuth_deg))
    scene = render(objects, D435_640, pose, np.random.default_rng(0), method="raycast")
    raw = organised_points(scene.frame.depth_m, scene.frame.camera)
    surface = find_work_surface(raw, TabletopConfig())
    assert surface is not None
    region = (scene.masks >= 0).astype(np.int32)
    return split_stacked(region, surface.height, surface.planar), scene.masks


def _best_iou(labels: np.ndarray, truth: np.ndarray) -> float:
    return max(
        float(((labels == j) & truth).sum() / ((labels == j) | truth).sum())
        for j in range(1, int(labels.max()) + 1)
    )


@pytest.mark.slow
@pytest.mark.parametrize("azimuth", [0, 60, 120, 200, 290])
def test_a_can_standing_on_a_box_is_split_from_it(azimuth: float) -> None:
    """A spam-tin-sized box (10 x 6 x 7 cm) with a soup can on it, seen from all round:
    two regions, each matching its object (measured IoU 0.945-0.986)."""
    box = _on(trimesh.creation.box([0.10, 0.06, 0.07]), "box")
    can = _on(trimesh.creation.cylinder(radius=0.033, height=0.10, sections=48), "can", 0.07)
    labels, truth = _split_as_one_region([box, can], azimuth)
    assert labels.max() == 2
    for k in range(2):
        assert _best_iou(labels, truth == k) > 0.9, k


@pytest.mark.slow
@pytest.mark.parametrize("category", ["mug", "bottle", "bowl", "cup", "can", "box"])
def test_one_object_is_never_split(category: str) -> None:
    """Single objects of every bundled shape (held-out procedural instances), from three
    sides: a mug's rim, a bottle's shoulders, a box's top are not support faces with
    something on them."""
    for seed, azimuth in ((5, 0), (17, 120), (29, 240)):
        obj = _on(make_object(category, 10_000 + seed), category)
        labels, _ = _split_as_one_region([obj], azimuth)
        assert labels.max() == 1, (category, seed)


def test_a_region_too_small_for_two_objects_or_without_height_is_left_alone() -> None:
    labels = np.zeros((40, 40), dtype=np.int32)
    labels[5:15, 5:15] = 1
    height = np.full((40, 40), np.nan)
    planar = np.zeros((40, 40, 2))
    assert (split_stacked(labels, height, planar) == labels).all()
    height[5:15, 5:15] = np.linspace(0.0, 0.2, 100).reshape(10, 10)
    assert (split_stacked(labels, height, planar) == labels).all()
