"""Objects standing on objects, split where the proposals left them as one region: rendered
scenes of a can on a box (split, each part matching its object) and of single objects of every
bundled shape (never split); objects standing in a bowl of their own colour kept apart from it,
whole, and the cone fit that tells a container's wall."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warpgrasp.pipelines.segmentation import segment_clutter
from warpgrasp.pipelines.segmentation.masks import dilate
from warpgrasp.pipelines.segmentation.merging import round_wall
from warpgrasp.pipelines.segmentation.stacking import split_stacked, trim_contained
from warpgrasp.pipelines.segmentation.support import find_work_surface
from warpgrasp.pipelines.segmentation.surface import organised_points
from warpgrasp.pipelines.tabletop import TabletopConfig
from warpgrasp.synthetic import D435_640, SceneObject, make_object, orbit_camera, render


def _on(
    mesh: trimesh.Trimesh, category: str, z: float = 0.0, xy: tuple[float, float] = (0.0, 0.0)
) -> SceneObject:
    m = mesh.copy()
    m.apply_translation([xy[0], xy[1], z - m.bounds[0, 2]])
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


def test_round_wall_finds_the_cone_an_arc_of_a_bowl_lies_on() -> None:
    """A third of a bowl's inner wall (6 cm radius at mid-height, widening 0.6 m per metre up,
    4 cm high), 1 mm noise and a tenth of flying pixels, the fit started 3 cm off the axis
    (an object standing off-centre): the axis within 1.5 mm, the radius within 1 mm, the
    widening within 0.03, the median residual under 1.5 mm (measured: 0.5 mm, 0.3 mm, 0.01,
    0.7 mm)."""
    rng = np.random.default_rng(3)
    n = 900
    turn = rng.uniform(0.0, 2.0 * np.pi / 3.0, n)
    h = rng.uniform(0.02, 0.06, n)
    r = 0.06 + 0.6 * (h - h.mean())
    axis = np.array([0.41, -0.12])
    xy = axis + np.column_stack([r * np.cos(turn), r * np.sin(turn)])
    xy += rng.normal(scale=0.001, size=xy.shape)
    flying = rng.random(n) < 0.1
    xy[flying] += rng.uniform(-0.02, 0.02, size=(int(flying.sum()), 2))
    found, radius, widening, residual = round_wall(xy, h, axis + np.array([0.03, 0.0]))
    assert np.linalg.norm(found - axis) < 0.0015
    assert abs(radius - 0.06) < 0.001
    assert abs(widening - 0.6) < 0.03
    assert residual < 0.0015


def _can_in_bowl(seed: int) -> list[SceneObject]:
    """A 4 cm can standing off-centre on the floor of held-out procedural bowl ``seed``."""
    bowl = make_object("bowl", 10_000 + seed)
    bowl.apply_translation([-bowl.bounds.mean(0)[0], -bowl.bounds.mean(0)[1], -bowl.bounds[0, 2]])
    at = (0.02, 0.0)
    hits, _, _ = bowl.ray.intersects_location([[at[0], at[1], 0.5]], [[0.0, 0.0, -1.0]])
    floor = float(hits[:, 2].min())
    can = trimesh.creation.cylinder(radius=0.02, height=0.105, sections=48)
    return [_on(bowl, "bowl"), _on(can, "can", floor, at)]


def test_a_region_grown_from_a_can_into_its_bowl_is_cut_back_to_the_can() -> None:
    """The can's region grown 10 px into the bowl around it (the floor at its foot, the wall
    behind it: what the real shaker's region took in tabletop_02), the bowl's the rest: the
    trim cuts the can's region back to the can (IoU measured 0.905, 0.589 before: what is left
    of the bowl in it is the floor within 5 mm of the can's foot) and gives the bowl back
    98.8% of its pixels."""
    objects = _can_in_bowl(1)
    pose = orbit_camera(np.zeros(2), 0.7, 50.0, 0.0)
    scene = render(objects, D435_640, pose, np.random.default_rng(0), method="raycast")
    raw = organised_points(scene.frame.depth_m, scene.frame.camera)
    surface = find_work_surface(raw, TabletopConfig())
    assert surface is not None
    can = scene.masks == 1
    grown = dilate(can, 10) & (scene.masks >= 0)
    labels = np.where(scene.masks >= 0, 1, 0).astype(np.int32)
    labels[grown] = 2
    iou = lambda m: float((m & can).sum() / (m | can).sum())  # noqa: E731
    assert iou(labels == 2) < 0.7  # the grown region is far from the can
    out = trim_contained(labels, surface.height, surface.planar)
    assert iou(out == 2) > 0.85
    assert ((out == 1) & (scene.masks == 0)).sum() >= 0.97 * (scene.masks == 0).sum()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_can_standing_in_a_bowl_of_its_colour_is_its_own_object(seed: int) -> None:
    """A 4 cm can standing off-centre on the floor of a procedural bowl (18-23 cm wide, 8.5-9
    cm high), rising 2.0-2.6 cm above its rim, both one teal (the hard case: tabletop_02's
    shaker was the bowl's colour in chromaticity, and the bowl's back wall joined it), seen
    from two sides through the whole segmenter: the can's mask is the can's (IoU measured 0.93
    in each view) with at most 104 of the bowl's pixels, and the bowl's mask the bowl's (IoU
    0.79-0.97: in this one colour some views lose the bowl's front lip, with or without the
    test). Without the containment test (merging.stands_in false) the can joined the bowl or
    took its wall: can IoU 0.10-0.18 in 5 of the 6 views, up to 3,157 bowl pixels with it."""
    objects = _can_in_bowl(seed)
    for azimuth in (0, 200):
        pose = orbit_camera(np.zeros(2), 0.7, 50.0, np.radians(azimuth))
        scene = render(objects, D435_640, pose, np.random.default_rng(seed), method="raycast")
        colour = scene.frame.color.astype(np.float64)
        seen = scene.masks >= 0
        brightness = colour[seen].mean(axis=1, keepdims=True) / 255.0
        colour[seen] = np.array([60.0, 200.0, 190.0]) * 1.2 * brightness  # under 255
        scene.frame.color[:] = colour.astype(np.uint8)
        masks = segment_clutter(scene.frame).masks
        bowl_truth, can_truth = scene.masks == 0, scene.masks == 1
        ious = [float((m & can_truth).sum() / (m | can_truth).sum()) for m in masks]
        can_mask = masks[int(np.argmax(ious))]
        assert max(ious) > 0.85, (seed, azimuth, ious)
        assert (can_mask & bowl_truth).sum() <= 250, (seed, azimuth)
        bowl_iou = max(float((m & bowl_truth).sum() / (m | bowl_truth).sum()) for m in masks)
        assert bowl_iou > 0.72, (seed, azimuth, bowl_iou)
