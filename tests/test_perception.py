"""Perception: outlier filtering, and the weight-free default on scenes with known truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.clouds import CloudConfig, clean_cloud
from warpgrasp.pipelines.perception import Perception
from warpgrasp.synthetic import D435_640, tabletop_scene


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_dbscan_cleaning_drops_planted_outliers_and_keeps_the_object() -> None:
    rng = np.random.default_rng(0)
    # an object's visible surface: a 3 cm sphere cap 70 cm away, 2 mm apart
    sphere = rng.normal(size=(3000, 3))
    sphere = 0.03 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    obj = sphere[sphere[:, 2] < 0] + np.array([0.0, 0.0, 0.7])
    far = rng.uniform(-0.3, 0.3, size=(60, 3)) + np.array(
        [0.0, 0.0, 1.2]
    )  # scattered flying pixels
    speck = rng.normal(size=(40, 3)) * 0.002 + np.array([0.15, 0.0, 0.7])  # a separate speck
    pts = np.vstack([obj, far, speck])
    keep = np.zeros(len(pts), dtype=bool)
    keep[clean_cloud(pts, D435_640)] = True
    n = len(obj)
    assert keep[:n].mean() > 0.95
    assert not keep[n:].any()


def patch(centre: tuple[float, float, float], size: float, step: float = 0.002) -> np.ndarray:
    """A square patch of points facing the camera, ``size`` metres wide, ``step`` apart."""
    g = np.arange(0.0, size, step)
    u, v = np.meshgrid(g, g)
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)]) + np.asarray(centre)


def test_pieces_of_one_object_parted_by_missing_depth_are_kept_together() -> None:
    # a mug seen from above, its rim without depth: the outer wall with its handle, and 15 mm
    # behind it the inside; a small piece 10 mm beside the wall (its handle, cut off); a
    # neighbour's patch 6 cm away and a few specks near it stay out
    wall = patch((0.0, 0.0, 0.70), 0.05)
    inside = patch((0.0, -0.03, 0.715), 0.04)  # 15 mm deeper than the wall, as big
    handle = patch((0.06, 0.02, 0.70), 0.02)  # 100 points: 16% of the wall's
    neighbour = patch((0.11, 0.0, 0.70), 0.03)  # 6 cm past the wall's edge
    specks = patch((0.0, 0.06, 0.70), 0.004)  # 4 points, 10 mm beyond the wall's top edge
    parts = [wall, inside, handle, neighbour, specks]
    pts = np.vstack(parts)
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    kept = np.bincount(owner[clean_cloud(pts, D435_640)], minlength=len(parts))
    share = kept / [len(p) for p in parts]
    # measured: 98%, 97% and 88% kept (the outlier test takes a small piece's edges)
    assert share[0] > 0.94 and share[1] > 0.94 and share[2] > 0.75
    assert share[3] == 0 and share[4] == 0
    # the dominant piece alone without the join: the handle and the inside are lost
    alone = np.bincount(
        owner[clean_cloud(pts, D435_640, CloudConfig(join_min_share=None))], minlength=len(parts)
    )
    assert alone[1] == 0 and alone[2] == 0


def test_a_small_piece_beside_a_big_body_is_kept_and_a_speck_is_not() -> None:
    # a mug's handle seen from 0.9 m, its roots lost to flying pixels: 30 voxels, 1.5% of a
    # 10 cm body's, 27 mm from it (the rendered mug-on-tree frames' handles: 19-50 voxels,
    # 1.4-3%, up to 27 mm); a 12-voxel speck 27 mm beyond the body's other edge
    body = patch((0.0, 0.0, 0.70), 0.10)
    handle = patch((0.125, 0.04, 0.70), 0.012)
    speck = patch((0.0, 0.125, 0.70), 0.008)
    parts = [body, handle, speck]
    pts = np.vstack(parts)
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    kept = np.bincount(owner[clean_cloud(pts, D435_640)], minlength=len(parts))
    share = kept / [len(p) for p in parts]
    # measured: 92% of the body, 44% of the handle (the outlier test takes a piece's edges)
    assert share[0] > 0.85 and share[1] > 0.3
    assert share[2] == 0
    # by share alone (the rule before) the handle is lost
    alone = clean_cloud(pts, D435_640, CloudConfig(join_min_voxels=10**9))
    assert not (owner[alone] == 1).any()


def test_a_small_piece_seen_through_an_opening_of_the_body_stays_out() -> None:
    # a container's rim as a ring, and inside its opening, 25 mm deeper, a 30-voxel piece of
    # its floor (the mixed readings of a stereo shadow: on a rendered household mug such a
    # piece turned its fit from 3.1 to 4.5 mm and its name to unknown): within the body's
    # outline in the image, so it does not join; the same piece beside the ring does
    ring = patch((0.0, 0.0, 0.70), 0.10)
    ring = ring[(np.abs(ring[:, 0] - 0.05) > 0.02) | (np.abs(ring[:, 1] - 0.05) > 0.02)]
    floor = patch((0.044, 0.044, 0.725), 0.012)
    beside = patch((0.125, 0.044, 0.70), 0.012)
    for piece, joins in ((floor, False), (beside, True)):
        pts = np.vstack([ring, piece])
        kept = clean_cloud(pts, D435_640)
        assert (kept >= len(ring)).any() == joins


def test_cleaning_caps_a_big_object_at_max_points_and_still_drops_its_outliers() -> None:
    rng = np.random.default_rng(1)
    # a 20 x 20 cm plate 70 cm away, 1 mm apart (40,000 points), and 30 points 2 cm above it
    grid = np.stack(np.meshgrid(np.arange(200), np.arange(200)), -1).reshape(-1, 2) * 0.001
    plate = np.column_stack([grid - 0.1, np.full(len(grid), 0.7)])
    strays = np.column_stack([rng.uniform(-0.1, 0.1, (30, 2)), np.full(30, 0.68)])
    pts = np.vstack([plate, strays])
    keep = clean_cloud(pts, D435_640, CloudConfig(max_points=4000))
    assert len(keep) == 4000
    assert len(np.unique(keep)) == len(keep)
    assert (keep < len(plate)).all()


@pytest.mark.slow
def test_clouds_cleaned_on_threads_are_the_clouds_cleaned_one_by_one() -> None:
    scene = tabletop_scene(["mug", "box", "bottle", "bowl"], seed=3, distance=0.85)
    serial = Perception(cloud_threads=1)(scene.frame)
    threaded = Perception(cloud_threads=2)(scene.frame)
    assert len(serial.objects) == len(threaded.objects) == 4
    for a, b in zip(serial.objects, threaded.objects, strict=True):
        np.testing.assert_array_equal(a.points, b.points)  # each mask draws from its own rng
        np.testing.assert_array_equal(a.mask, b.mask)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_default_segments_synthetic_tabletops(seed: int) -> None:
    cats = ["mug", "box", "bottle", "bowl", "cup"]
    scene = tabletop_scene(cats, seed=seed, distance=0.85)
    res = Perception()(scene.frame)
    assert res.plane is not None
    up_world = scene.camera_pose[:3, :3] @ res.plane.normal
    assert up_world[2] > 0.99  # the table's normal, pointing up
    assert len(res.objects) == len(cats)  # nothing split, nothing merged, nothing extra
    for k in range(len(cats)):
        truth = scene.masks == k
        best = max(iou(o.mask, truth) for o in res.objects)
        assert best > 0.8, (k, cats[k], best)


@pytest.mark.slow
def test_default_on_1280x720() -> None:
    from warpgrasp.synthetic import D435_1280

    scene = tabletop_scene(["can", "plate", "mug"], seed=3, camera=D435_1280, distance=0.9)
    res = Perception()(scene.frame)
    assert len(res.objects) == 3


@pytest.mark.slow
def test_max_objects_and_empty_table() -> None:
    scene = tabletop_scene(["mug", "box", "cup"], seed=4)
    assert len(Perception()(scene.frame, max_objects=2).objects) == 2
    empty = tabletop_scene([], seed=5)
    assert Perception()(empty.frame).objects == []


@pytest.mark.shared_data
@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "count"), [("tabletop_00", 10), ("tabletop_04", 4), ("tabletop_07", 5)]
)
def test_real_tabletops(shared_data: Path, name: str, count: int) -> None:
    frame = RGBDFrame.load(shared_data / "frames" / name)
    res = Perception()(frame)
    assert res.plane is not None
    # real clutter: every object found, at most one spurious extra (reported in docs/BENCHMARKS.md)
    assert count - 1 <= len(res.objects) <= count + 1


def _crop_bottom(frame: RGBDFrame, rows: int) -> RGBDFrame:
    """The frame with its bottom ``rows`` cut off (the same camera, a shorter image)."""
    from dataclasses import replace

    h = frame.depth.shape[0] - rows
    camera = replace(frame.camera, height=h)
    return RGBDFrame(frame.color[:h].copy(), frame.depth[:h].copy(), camera, frame.frame_id)


@pytest.mark.slow
def test_an_object_cut_by_the_image_edge_is_kept_and_a_floating_one_is_not() -> None:
    """A tall box whose base is below the image's bottom edge still stands on the table: the
    table under it is out of view. The same box floating 15 cm up (held by a hand, an arm
    reaching in) is not on the table: the table under it is in view."""
    from warpgrasp.synthetic import SceneObject, look_at, place_objects, render

    rng = np.random.default_rng(2)
    (box,) = place_objects(["box"], rng)
    eye = np.array([0.55, 0.0, 0.45])
    pose = look_at(eye, box.mesh.bounds.mean(0))
    scene = render([box], D435_640, pose, rng)
    rows = np.flatnonzero((scene.masks == 0).any(1))
    cut = scene.frame.depth.shape[0] - (rows.min() + rows.max()) // 2  # its lower half gone
    cropped = _crop_bottom(scene.frame, int(cut))
    res = Perception()(cropped)
    assert len(res.objects) == 1
    assert iou(res.objects[0].mask, scene.masks[: cropped.depth.shape[0]] == 0) > 0.9

    lifted = box.mesh.copy().apply_translation([0.0, 0.0, 0.15])
    floating = render([SceneObject("box", lifted, box.pose)], D435_640, pose, rng)
    assert (floating.masks == 0).sum() > 2000  # in view, whole
    assert Perception()(floating.frame).objects == []


def test_an_object_lying_flat_is_found_by_colour_and_a_sticker_is_not() -> None:
    """A marker-sized bar lying flat 1.1 m away rises 1 cm, inside the depth noise threshold
    there: the colour pass finds it. A coloured sticker (0.5 mm) looks as different but has no
    height: it is not an object."""
    import trimesh

    from warpgrasp.synthetic import SceneObject, look_at, render

    def flat(extents, xy):
        mesh = trimesh.creation.box(extents=extents)
        mesh.apply_translation([xy[0], xy[1], extents[2] / 2])
        return SceneObject("box", mesh, np.eye(4))

    rng = np.random.default_rng(3)
    bar = flat([0.13, 0.02, 0.010], (0.0, 0.05))
    sticker = flat([0.08, 0.05, 0.0005], (0.0, -0.12))
    eye = np.array([0.75, 0.0, 0.8])  # about 1.1 m from the objects
    scene = render([bar, sticker], D435_640, look_at(eye, np.array([0.0, 0.0, 0.0])), rng)
    res = Perception()(scene.frame)
    assert (scene.masks == 0).sum() > 300 and (scene.masks == 1).sum() > 300  # both in view
    assert len(res.objects) == 1, [o.mask.sum() for o in res.objects]
    assert iou(res.objects[0].mask, scene.masks == 0) > 0.6
