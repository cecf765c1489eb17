"""The clutter segmenter, part by part (boundary cues, proposals, merging, verification), the
benchmark metric, and the whole on rendered clutter and on the real annotated frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.frames import CameraIntrinsics, RGBDFrame
from warpgrasp.pipelines.segmentation import segment_clutter
from warpgrasp.pipelines.segmentation.boundaries import concave_bend, depth_steps
from warpgrasp.pipelines.segmentation.merging import (
    MergeConfig,
    adjacency,
    merge_parts,
    within_round,
)
from warpgrasp.pipelines.segmentation.metrics import (
    label_image,
    score_points,
    score_segmentation,
)
from warpgrasp.pipelines.segmentation.proposals import fill_enclosed, grow_regions, seed_regions
from warpgrasp.pipelines.segmentation.surface import organised_points
from warpgrasp.pipelines.tabletop import segment_tabletop
from warpgrasp.synthetic import clutter_scene, tabletop_scene

CAM = CameraIntrinsics(200, 100, 300.0, 300.0, 100.0, 50.0, 0.001)


def plane_depth(normal: np.ndarray, offset: float, cam: CameraIntrinsics = CAM) -> np.ndarray:
    """Depth (H, W) of the plane n·x + d = 0 seen by ``cam``."""
    u = (np.arange(cam.width) - cam.cx) / cam.fx
    v = (np.arange(cam.height) - cam.cy) / cam.fy
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), -1)
    return -offset / (rays @ normal)


# -- boundary cues ---------------------------------------------------------------------------


def test_a_slanted_plane_has_no_bend_and_no_step() -> None:
    n = np.array([0.0, -0.7, -0.7])
    depth = plane_depth(n / np.linalg.norm(n), 0.6)
    pts = organised_points(depth, CAM)
    assert concave_bend(pts, 4, CAM.fx).max() < 0.5  # degrees; a plane is flat whatever its slant
    assert not depth_steps(pts, 0.03, 0.01).any()


def test_a_concave_fold_is_a_crease_and_a_convex_one_is_not() -> None:
    # two planes at 90° meeting 0.8 m ahead: the nearer of the two is a valley (concave), the
    # farther a ridge (convex), as a box's own edge
    fold = np.array([0.0, 0.0, 0.8])
    a, b = np.array([1.0, 0.0, -1.0]) / np.sqrt(2), np.array([-1.0, 0.0, -1.0]) / np.sqrt(2)
    da, db = plane_depth(a, -a @ fold), plane_depth(b, -b @ fold)
    bend_v = concave_bend(organised_points(np.minimum(da, db), CAM), 4, CAM.fx)
    bend_r = concave_bend(organised_points(np.maximum(da, db), CAM), 4, CAM.fx)
    mid = int(CAM.cx)
    assert bend_v[50, mid - 1 : mid + 2].max() > 80  # measured 90°
    assert bend_r.max() < 0.5  # convex: no boundary (measured 0)
    assert bend_v[50, 20] < 0.5  # away from the fold, flat (measured 0)


def test_the_bend_measured_where_asked_is_the_whole_images_there_and_zero_elsewhere() -> None:
    fold = np.array([0.0, 0.0, 0.8])
    a, b = np.array([1.0, 0.0, -1.0]) / np.sqrt(2), np.array([-1.0, 0.0, -1.0]) / np.sqrt(2)
    pts = organised_points(np.minimum(plane_depth(a, -a @ fold), plane_depth(b, -b @ fold)), CAM)
    where = np.zeros(pts.shape[:2], dtype=bool)
    mid = int(CAM.cx)
    where[:3, :] = True  # the image's top rows: arms reach past the border
    where[40:60, mid - 10 : mid + 10] = True  # across the fold
    full = concave_bend(pts, 4, CAM.fx)
    part = concave_bend(pts, 4, CAM.fx, where=where)
    np.testing.assert_array_equal(part[where], full[where])
    assert part[where].max() > 80 and not part[~where].any()
    assert not concave_bend(pts, 4, CAM.fx, where=np.zeros_like(where)).any()


def test_a_depth_step_marks_both_sides_and_missing_depth_does_not() -> None:
    depth = np.full((CAM.height, CAM.width), 0.8)
    depth[:, 100:] = 0.6  # an object 20 cm in front
    depth[10:20, 10:20] = 0.0  # no reading
    steps = depth_steps(organised_points(depth, CAM), 0.03, 0.01)
    assert steps[:, 99].all() and steps[:, 100].all()
    assert not steps[:, :98].any() and not steps[:, 102:].any()


# -- proposals -------------------------------------------------------------------------------


def test_seeds_break_a_thin_bridge_and_growth_gives_the_cut_back() -> None:
    area = np.zeros((40, 60), dtype=bool)
    area[5:35, 5:25] = area[5:35, 35:55] = True
    area[18:20, 25:35] = True  # a 2-pixel bridge: a gap in a cut line
    cuts = np.zeros_like(area)
    assert seed_regions(area, cuts, 10, erode_px=0).max() == 1
    seeds = seed_regions(area, cuts, 10, erode_px=2)
    assert seeds.max() == 2
    grown = grow_regions(seeds, area, 6.0)
    assert (grown[area] > 0).all()  # every pixel of the area belongs to a region again
    assert len(np.unique(grown[5:35, 5:25])) == 1 and len(np.unique(grown[5:35, 35:55])) == 1


def test_a_bowls_floor_open_at_the_front_joins_the_bowl() -> None:
    labels = np.zeros((40, 40), dtype=np.int32)
    labels[5:30, 5:9] = labels[5:30, 31:35] = labels[5:9, 5:35] = 1  # walls left, right, back
    labels[36:39, 20:22] = 2  # something else, below: not enclosed by region 1
    filled = fill_enclosed(labels)
    assert (filled[10:29, 10:30] == 1).all()  # the floor, open towards the camera (below)
    assert (filled[36:39, 20:22] == 2).all() and (filled[32:40, :] != 1).all()


# -- merging ---------------------------------------------------------------------------------


def _two_regions(part_color: tuple[int, int, int], part_low: bool):
    labels = np.zeros((40, 60), dtype=np.int32)
    labels[5:35, 5:40] = 1  # a body
    labels[10:25, 40:50] = 2  # a part beside it
    color = np.zeros((40, 60, 3), dtype=np.uint8)
    color[labels == 1] = (200, 40, 40)
    color[labels == 2] = part_color
    height = np.full((40, 60), 0.05)
    height[30:35, 5:40] = 0.005  # the body stands on the table
    if part_low:
        height[22:25, 40:50] = 0.005
    # positions along the table: one millimetre a pixel, so the part lies beside the body
    ys, xs = np.mgrid[0:40, 0:60]
    planar = np.stack([xs, ys], -1) * 0.001
    return labels, color, height, np.ones((40, 60), dtype=bool), planar


def test_a_part_the_colour_of_its_body_that_does_not_stand_joins_it() -> None:
    labels, color, height, over, planar = _two_regions((190, 38, 42), part_low=False)
    merged = merge_parts(labels, color, height, over, planar, MergeConfig(min_object_px=20))
    assert merged.max() == 1


def test_an_object_of_another_colour_resting_against_it_stays_apart() -> None:
    labels, color, height, over, planar = _two_regions((40, 40, 200), part_low=False)
    assert (
        merge_parts(labels, color, height, over, planar, MergeConfig(min_object_px=20)).max() == 2
    )


def test_a_tiny_piece_joins_its_neighbour_whatever_its_colour() -> None:
    labels, color, height, over, planar = _two_regions((40, 40, 200), part_low=True)
    assert (
        merge_parts(labels, color, height, over, planar, MergeConfig(min_object_px=200)).max() == 1
    )


def _inside_and_outside(part_height: float, part_top: float):
    """A cup's outside (region 1) and a region (2) seen above it in the image that lies, on
    the table, within the outside's footprint, from ``part_height`` up to ``part_top``; a
    shade of the outside's colour that the colour rule alone would not join."""
    labels = np.zeros((40, 40), dtype=np.int32)
    labels[15:38, 5:35] = 1
    labels[5:15, 10:30] = 2
    color = np.zeros((40, 40, 3), dtype=np.uint8)
    color[labels == 1] = (180, 60, 60)
    color[labels == 2] = (150, 70, 60)  # shaded, slightly off: chromaticity 0.07 away
    height = np.zeros((40, 40))
    height[15:38, 5:35] = np.linspace(0.005, 0.08, 23)[:, None]
    height[5:15, 10:30] = np.linspace(part_height, part_top, 10)[:, None]
    ys, xs = np.mgrid[0:40, 0:40]
    planar = np.stack([xs, 40 - np.abs(ys - 20)], -1) * 0.002  # region 2 folds back over 1
    return labels, color, height, np.ones((40, 40), dtype=bool), planar


def test_an_inside_within_the_footprint_joins_an_object_on_top_or_rising_out_does_not() -> None:
    config = MergeConfig(min_object_px=20)
    inside = _inside_and_outside(0.01, 0.07)  # down to the cup's floor, below its rim
    assert merge_parts(*inside, config).max() == 1
    on_top = _inside_and_outside(0.085, 0.12)  # above the whole's top: standing on it
    assert merge_parts(*on_top, config).max() == 2
    rising = _inside_and_outside(0.01, 0.12)  # from its floor to well above its rim
    assert merge_parts(*rising, config).max() == 2


def test_a_handle_joins_its_body_though_the_table_shows_through_its_loop() -> None:
    labels, color, height, over, planar = _two_regions((200, 40, 40), part_low=False)
    labels[13:22, 42:48] = 0  # the handle's loop: the table seen through it
    color[13:22, 42:48] = (90, 90, 90)
    own = labels > 0  # the region's own pixels, before the loop is filled in
    labels = fill_enclosed(labels)
    assert (labels[13:22, 42:48] == 2).all()  # the loop now belongs to the handle's mask
    config = MergeConfig(min_object_px=20)
    assert merge_parts(labels, color, height, over, planar, config, core=own).max() == 1
    # judged on every pixel, the table's grey in the loop makes the handle another
    # chromaticity; its hue stays red, and a part that carries its body's surface on (here
    # flat) joins by hue
    assert merge_parts(labels, color, height, over, planar, config).max() == 1
    no_hue = MergeConfig(min_object_px=20, cap_hue_deg=0.0)
    assert merge_parts(labels, color, height, over, planar, no_hue).max() == 2


def test_adjacency_counts_the_shared_border() -> None:
    labels = np.zeros((10, 10), dtype=np.int32)
    labels[:, :5], labels[:, 5:] = 1, 2
    labels[0, 0] = 3
    adj = adjacency(labels)
    assert adj[(1, 2)] == 10 and adj[(1, 3)] == 2 and (2, 3) not in adj


# -- metrics ---------------------------------------------------------------------------------


def test_overlap_f_is_one_for_the_truth_and_drops_for_a_merge() -> None:
    truth = np.zeros((20, 40), dtype=np.int64)
    truth[5:15, 2:18], truth[5:15, 22:38] = 1, 2
    perfect = score_segmentation(truth.copy(), truth)
    assert perfect.f_measure == pytest.approx(1.0) and perfect.objects_over_75 == 1.0
    assert perfect.boundary_f_measure == pytest.approx(1.0)
    merged = np.where(truth > 0, 1, 0)
    s = score_segmentation(merged, truth)
    # one prediction matches one object: precision 160/320, recall 160/320
    assert s.precision == pytest.approx(0.5) and s.recall == pytest.approx(0.5)
    # the matched object's F is 2*160/(320+160) = 0.67, not over 0.75; the other is unmatched
    assert s.objects_over_75 == 0.0


def test_point_score_counts_alone_merged_missed_and_spurious() -> None:
    a = np.zeros((20, 20), dtype=bool)
    a[2:8, 2:8] = True
    b = np.zeros_like(a)
    b[10:18, 2:18] = True
    c = np.zeros_like(a)
    c[0:2, 15:20] = True
    s = score_points([a, b, c], [(4, 4), (5, 12), (15, 12), (19, 9)], tolerance_px=0)
    assert (s.alone, s.merged, s.missed, s.spurious) == (1, 2, 1, 1)


# -- the whole segmenter ---------------------------------------------------------------------


@pytest.mark.slow
def test_rendered_clutter_beats_the_tabletop_segmenter() -> None:
    fs_new, fs_old = [], []
    for seed in (1, 3, 5):
        rng = np.random.default_rng(seed)
        cats = list(rng.choice(["mug", "box", "bottle", "bowl", "cup", "can", "plate"], 5))
        scene = clutter_scene(cats, seed=seed)
        truth = scene.masks + 1
        for fn, out in ((segment_clutter, fs_new), (segment_tabletop, fs_old)):
            out.append(score_segmentation(label_image(fn(scene.frame).masks, truth.shape), truth))
    f_new = np.mean([s.f_measure for s in fs_new])
    f_old = np.mean([s.f_measure for s in fs_old])
    assert f_new > 0.9, f_new  # measured 0.967 on these seeds
    assert f_new > f_old + 0.15, (f_new, f_old)  # the tabletop segmenter's: 0.684


@pytest.mark.slow
def test_a_wide_frame_is_segmented_at_every_second_pixel_and_masks_come_back_full_size() -> None:
    """1280x720 is segmented at 640x360 (measured on 12 rendered scenes: F 0.881 against
    0.901 at full size, 0.43 s against 1.47 s): the sampled frame's intrinsics put every
    sampled pixel's point where it was, and the masks come back at the frame's size."""
    from warpgrasp.pipelines.segmentation import _every_nth_pixel
    from warpgrasp.synthetic import D435_1280

    scene = clutter_scene(["box", "mug", "can", "bottle"], seed=2, camera=D435_1280)
    small = _every_nth_pixel(scene.frame, 2)
    assert small.depth.shape == (360, 640) and small.camera.width == 640
    full_pts = organised_points(scene.frame.depth_m, scene.frame.camera)[::2, ::2]
    np.testing.assert_allclose(organised_points(small.depth_m, small.camera), full_pts)
    seg = segment_clutter(scene.frame)
    assert seg.masks and all(m.shape == (720, 1280) for m in seg.masks)
    truth = scene.masks + 1
    score = score_segmentation(label_image(seg.masks, truth.shape), truth)
    assert score.f_measure > 0.85, score.f_measure  # measured 0.941 (0.941 at full size too)


def test_a_wall_or_a_few_readings_give_no_objects() -> None:
    color = np.full((CAM.height, CAM.width, 3), 128, np.uint8)
    wall = np.full((CAM.height, CAM.width), 900, np.uint16)  # a wall facing the camera
    assert segment_clutter(RGBDFrame(color, wall, CAM)).masks == []
    sparse = np.zeros_like(wall)
    sparse[::7, ::9] = 700  # scattered readings, nothing connected
    assert segment_clutter(RGBDFrame(color, sparse, CAM)).masks == []


def test_a_round_wholes_circle_holds_its_inside_and_nothing_else_is_round() -> None:
    """A cup's outside seen from the front is an arc of its rim; its inside, seen over the
    rim, lies behind the arc: out of the arc's hull, inside its circle."""
    rng = np.random.default_rng(0)
    t = rng.uniform(np.pi * 1.1, np.pi * 1.9, 400)  # the front arc of a 4 cm rim
    arc = 0.04 * np.column_stack([np.cos(t), np.sin(t)]) + np.array([0.3, 0.5])
    arc += rng.normal(scale=0.001, size=arc.shape)
    inside = rng.uniform(-0.02, 0.02, (200, 2)) + np.array([0.3, 0.51])  # behind the arc
    beside = inside + np.array([0.09, 0.0])
    assert within_round(inside, arc, 0.005, 0.15) == 1.0
    assert within_round(beside, arc, 0.005, 0.15) == 0.0
    line = np.column_stack([np.linspace(0, 0.2, 100), np.full(100, 0.5)])  # a box's face
    assert within_round(inside, line, 0.005, 0.15) == 0.0
    assert within_round(inside * 10, arc * 10, 0.005, 0.15) == 0.0  # a 40 cm "cup": no


def _stud_on_a_brick(stud_rgb, stud_top_m):
    """A 40x40 mm brick top (label 1, 30 mm high, its edge on the table) with a 10x10 mm
    stud (label 2) on it; 1 px = 1 mm along the table."""
    labels = np.zeros((60, 60), np.int32)
    labels[10:50, 10:50] = 1
    labels[25:35, 25:35] = 2
    height = np.where(labels == 1, 0.03, np.nan)
    height[10:50, 10] = 0.005  # the brick's foot, on the table
    height[labels == 2] = stud_top_m
    color = np.zeros((60, 60, 3), np.uint8)
    color[labels == 1] = (100, 150, 50)
    color[labels == 2] = stud_rgb
    ys, xs = np.mgrid[0:60, 0:60]
    planar = np.stack([xs, ys], -1) / 1000.0
    return merge_parts(labels, color, height, labels > 0, planar, MergeConfig(), 20)


def test_a_small_feature_of_its_wholes_colour_rising_from_its_top_joins_it() -> None:
    """A brick's stud (a chromaticity 0.025 away, just past what the border test allows) joins
    the brick; something taller than a feature, or of another colour, stays apart."""
    assert _stud_on_a_brick((107, 147, 46), 0.05).max() == 1  # rises 2 cm: a stud
    assert _stud_on_a_brick((107, 147, 46), 0.07).max() == 2  # rises 4 cm: put on it
    assert _stud_on_a_brick((120, 140, 40), 0.05).max() == 2  # another colour (0.074 away)


def _box_top_and_front(top_rgb, front_rgb, folded_up: bool = False):
    """A lying box seen from the front and above: its top face (label 1, 30 mm up, 50 x 50
    mm) over its front face (label 2, from the table up to the top's front edge); 1 px along
    the image = 2 mm along the table. ``folded_up``: the second face rises from the top's
    back edge instead, 30 to 80 mm (a wall standing on a slab)."""
    labels = np.zeros((50, 40), np.int32)
    labels[5:25, 5:35] = 1
    labels[25:45, 5:35] = 2
    ys, xs = np.mgrid[0:50, 0:40]
    x = xs * 0.002
    y = np.where(labels == 1, (25 - ys) * 0.0025, 0.0)  # the top recedes, the front is upright
    height = np.where(labels == 1, 0.03, (45 - ys) * 0.0015)
    if folded_up:
        y = np.where(labels == 2, 0.05, y)
        height = np.where(labels == 2, 0.03 + (45 - ys) * 0.0025, height)
    height = np.where(labels > 0, height, np.nan)
    color = np.zeros((50, 40, 3), np.uint8)
    color[labels == 1] = top_rgb
    color[labels == 2] = front_rgb
    planar = np.stack([x, y], -1)
    return labels, color, height, labels > 0, planar


def test_a_washed_out_top_joins_its_saturated_front_and_one_rising_above_it_does_not() -> None:
    """A lying brick's top in the light is its front's hue at half its saturation
    (tabletop_04); the two faces join as one object. Another hue, or a face rising 5 cm over
    the other (something standing on it), keeps them apart."""
    config = MergeConfig(min_object_px=20)
    washed, saturated = (215, 205, 150), (215, 185, 40)  # saturation 0.26 and 0.65, 52 deg
    assert merge_parts(*_box_top_and_front(washed, saturated), config).max() == 1
    without = MergeConfig(min_object_px=20, face_saturation_ratio=np.inf)
    assert merge_parts(*_box_top_and_front(washed, saturated), without).max() == 2
    assert merge_parts(*_box_top_and_front((150, 205, 215), saturated), config).max() == 2
    folded = _box_top_and_front(washed, saturated, folded_up=True)
    assert merge_parts(*folded, config).max() == 2


STACKED = ("soup can", "spam tin", "eraser on the red container", "red container under the eraser")


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_annotated_frames(shared_data: Path) -> None:
    ann = json.loads((shared_data / "annotations.json").read_text())
    alone = objects = spurious = missed = 0
    for name, objs in ann.items():
        if name.startswith("_"):
            continue
        frame = RGBDFrame.load(shared_data / "frames" / name)
        masks = segment_clutter(frame).masks
        s = score_points(masks, [tuple(o["xy"]) for o in objs])
        alone += s.alone
        objects += s.objects
        spurious += s.spurious
        missed += s.missed
        if name == "tabletop_07":  # the red mug's inside, seen over its rim, is the mug
            assert s.spurious == 0, s.spurious
        if name in ("tabletop_00", "tabletop_04", "tabletop_07"):  # the spaced-out frames:
            assert len(masks) == len(objs), (name, len(masks))  # one mask an object (the brick)
        # no table patch, chair edge or shadow line where a bin's floor meets its wall: at
        # most one piece of an object a frame (measured: a brick's face, a marker in a mug, a
        # toy's legs; a toy's red tip joins it by its hue)
        assert s.spurious <= 1, (name, s.spurious)
        for j, o in enumerate(objs):  # stacked: the soup can on the spam tin, the eraser on
            if o["what"] in STACKED:  # its container, each alone in its mask
                assert j in s.alone_ids, (name, o["what"])
        for j, o in enumerate(objs):
            if "bowl" in o["ok"]:  # a bowl's middle pixel is inside its own mask
                assert s.owner[j] >= 0, (name, o["what"])
    assert objects == 43
    assert alone >= 39, alone  # measured 41 of 43 (36 before the stacking split; tabletop: 22)
    # measured 3 over the six frames (4 before the washed-out face test, 5 before the hue test)
    assert spurious <= 5, spurious
    assert missed == 0, missed  # the marker lying by tabletop_06's coffee bag was, at 2.4 mm


@pytest.mark.shared_data
@pytest.mark.slow
def test_osd_learn_scenes(shared_data: Path) -> None:
    from PIL import Image

    scenes = sorted((shared_data / "osd_learn").glob("*/labels.png"))[::5]
    fs = []
    for lp in scenes:
        truth = np.array(Image.open(lp)).astype(np.int64)
        masks = segment_clutter(RGBDFrame.load(lp.parent)).masks
        fs.append(score_segmentation(label_image(masks, truth.shape), truth).f_measure)
    assert np.mean(fs) > 0.8, np.mean(fs)  # measured 0.88 on these 9 (all 45: 0.875)


@pytest.mark.slow
def test_the_setting_picks_the_segmenter_and_a_wrong_one_is_named() -> None:
    from warpgrasp.pipelines.factory import build_pipeline
    from warpgrasp.settings import Settings, SettingsError

    pipeline = build_pipeline(Settings.from_env({}), {})
    assert pipeline.perception.default_segmenter == "clutter"  # the default
    settings = Settings.from_env({"WARPGRASP_GEOMETRIC_SEGMENTER": "tabletop"})
    tabletop = build_pipeline(settings, {})
    assert tabletop.perception.default_segmenter == "tabletop"
    scene = clutter_scene(["box", "can", "mug", "bottle"], seed=3)
    found = len(pipeline.perception(scene.frame).objects)
    baseline = len(tabletop.perception(scene.frame).objects)
    assert found > baseline  # measured: 3 of the 4 objects against 2
    with pytest.raises(SettingsError, match="GEOMETRIC_SEGMENTER"):
        Settings.from_env({"WARPGRASP_GEOMETRIC_SEGMENTER": "watershed"})


@pytest.mark.slow
def test_ray_casting_renders_what_splatting_does() -> None:
    from warpgrasp.synthetic import D435_640, look_at, place_objects, render

    objects = place_objects(["mug", "box", "bottle", "bowl", "cup"], np.random.default_rng(0))
    pose = look_at(np.array([0.5, 0.2, 0.6]), np.array([0.0, 0.0, 0.03]))
    splat = render(objects, D435_640, pose, np.random.default_rng(1), noise=False)
    cast = render(objects, D435_640, pose, np.random.default_rng(1), noise=False, method="raycast")
    seen = (splat.masks >= 0) | (cast.masks >= 0)
    assert (splat.masks == cast.masks)[seen].mean() > 0.96  # measured 0.983 (edges differ)
    both = (splat.masks >= 0) & (cast.masks >= 0)
    dz = np.abs(splat.frame.depth_m - cast.frame.depth_m)[both]
    assert np.median(dz) <= 0.002  # measured 1 mm, the depth unit
    with pytest.raises(ValueError, match="method"):
        render(objects, D435_640, pose, np.random.default_rng(1), method="pathtrace")


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_on_a_spaced_table_every_object_is_one_whole_mask(seed: int) -> None:
    """Spaced-out objects (the tabletop segmenter's home ground): each one mask, covering the
    whole visible object, a mug's or cup's inner wall over its rim included (measured IoU
    0.85-0.97 on these seeds; a mug's inner wall cut by creases on all sides was left out,
    0.77, before the merged objects took back the pixels above the table near them)."""
    from warpgrasp.pipelines.perception import Perception

    cats = ["mug", "box", "bottle", "bowl", "cup"]
    scene = tabletop_scene(cats, seed=seed, distance=0.85)
    res = Perception(default_segmenter="clutter")(scene.frame)
    assert len(res.objects) == len(cats)
    for k, cat in enumerate(cats):
        truth = scene.masks == k
        best = max((o.mask & truth).sum() / (o.mask | truth).sum() for o in res.objects)
        assert best > 0.8, (cat, best)


def test_a_flat_piece_under_an_object_is_its_base_and_one_beside_it_is_an_object() -> None:
    from warpgrasp.pipelines.segmentation.merging import join_flat_bases

    def rect(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        m = np.zeros((120, 160), dtype=bool)
        m[r0:r1, c0:c1] = True
        return m

    color = np.full((120, 160, 3), 200, dtype=np.uint8)  # a white bowl on a white table
    bowl = rect(20, 60, 40, 100)
    foot = rect(66, 72, 50, 90)  # 6 px under it, within its columns, its colour: its foot
    marker = rect(50, 56, 105, 150)  # lying beside it, out past its columns
    far = rect(100, 110, 10, 30)  # touching nothing
    masks = [bowl.copy()]
    left = join_flat_bases([foot, marker, far], masks, color, 1.0)
    assert len(left) == 2 and (left[0] == marker).all() and (left[1] == far).all()
    assert (masks[0] == (bowl | foot)).all()
    above = rect(6, 14, 50, 90)  # above it in the image: behind it, another object
    masks = [bowl.copy()]
    assert len(join_flat_bases([above], masks, color, 1.0)) == 1 and (masks[0] == bowl).all()
    color[foot] = (40, 40, 160)  # a blue marker lying right under it: another object
    masks = [bowl.copy()]
    assert len(join_flat_bases([foot], masks, color, 1.0)) == 1 and (masks[0] == bowl).all()


def test_convex_gain_is_small_for_one_convex_body_cut_in_two_and_large_for_a_step() -> None:
    """A brick's surface cut across (a cap and its body, the two ends of one brick) is no more
    concave joined than apart; a low box against a tall one meets it in a crease, and
    together they are centimetres more concave."""
    import trimesh

    from warpgrasp.pipelines.segmentation.merging import convex_gain_m

    def surface(extents, centre, n=3000):
        mesh = trimesh.creation.box(extents=extents)
        mesh.apply_translation(centre)
        pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=0)
        return pts

    brick = surface([0.12, 0.04, 0.04], [0.0, 0.0, 0.02])
    end = brick[:, 0] > 0.04
    xy = {1: brick[~end, :2], 2: brick[end, :2]}
    hs = {1: brick[~end, 2], 2: brick[end, 2]}
    assert convex_gain_m(xy, hs, 2, 1) < 0.002  # measured 0
    tall = surface([0.06, 0.06, 0.15], [0.0, 0.0, 0.075])
    low = surface([0.06, 0.06, 0.03], [0.06, 0.0, 0.015])
    xy = {1: tall[:, :2], 2: low[:, :2]}
    hs = {1: tall[:, 2], 2: low[:, 2]}
    assert convex_gain_m(xy, hs, 2, 1) > 0.008  # measured 17 mm


def test_footprint_and_table_grid_membership_match_their_geometry() -> None:
    """A square footprint grown by 1 cm holds a point 0.5 cm outside it and not one 2 cm out;
    the table grid's points are found over it, and within a reach of it, in one pass the
    same as in two."""
    from warpgrasp.pipelines.segmentation.merging import inside_footprint
    from warpgrasp.pipelines.tabletop import over_grid, over_grids

    square = np.array([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1], [0.05, 0.05]])
    pts = np.array([[0.05, 0.05], [0.105, 0.05], [0.12, 0.05], [0.05, -0.02]])
    assert inside_footprint(pts, square, 0.01).tolist() == [True, True, False, False]
    assert not inside_footprint(pts, square[:2], 0.01).any()  # no area: nothing inside
    grid = np.zeros((10, 10), dtype=bool)
    grid[2:8, 2:8] = True
    lo = np.array([0.0, 0.0])
    probe = np.random.default_rng(0).uniform(-0.02, 0.12, (500, 2))
    over, near = over_grids(grid, lo, probe, 0.01, (0.0, 0.02))
    inner = (probe >= 0.02).all(1) & (probe < 0.08).all(1)  # the grid's cells 2..7
    assert (over == inner).all() and (over_grid(grid, lo, probe, 0.01) == inner).all()
    # within the reach: two cells more along either axis (at most), never farther
    gap = np.maximum(np.maximum(0.02 - probe, probe - 0.08), 0.0)  # (P, 2) outside the cells
    assert near[inner].all() and near[(gap.max(1) > 0) & (gap.sum(1) <= 0.01)].all()
    assert not near[gap.max(1) > 0.03].any()


def _tip_on_a_lying_toy(tip_rgb, config: MergeConfig = MergeConfig()):
    """A toy lying on the table (a half cylinder of 2 cm radius, 1 mm pixels) whose last
    1 cm is ``tip_rgb``, the rest a washed-out orange; merged as the clutter segmenter does."""
    labels = np.zeros((60, 60), np.int32)
    labels[10:50, 5:45], labels[10:50, 45:55] = 1, 2
    ys, xs = np.mgrid[0:60, 0:60]
    across = (ys - 29.5) / 1000.0
    height = np.where(labels > 0, np.sqrt(np.clip(0.02**2 - across**2, 0, None)), np.nan)
    color = np.zeros((60, 60, 3), np.uint8)
    color[labels == 1] = (200, 150, 120)
    color[labels == 2] = tip_rgb
    planar = np.stack([xs, ys], -1) / 1000.0
    return merge_parts(labels, color, height, labels > 0, planar, config, 150)


def test_a_convex_tip_of_its_bodys_hue_joins_it_and_one_of_another_hue_does_not() -> None:
    """A saturated orange tip carrying the body's surface on (chromaticity 0.18 from the
    washed-out body, hue 1.6 deg) is the toy's; a blue one on the same surface is another
    object, and so is the orange tip when the hue test is off."""
    from dataclasses import replace

    assert _tip_on_a_lying_toy((240, 120, 40)).max() == 1
    assert _tip_on_a_lying_toy((60, 90, 200)).max() == 2
    no_hue = replace(MergeConfig(), cap_hue_deg=0.0)
    assert _tip_on_a_lying_toy((240, 120, 40), no_hue).max() == 2


@pytest.mark.slow
@pytest.mark.parametrize("seed", [4, 7])
def test_an_open_boxs_near_and_far_walls_are_one_object(seed: int) -> None:
    """Seen from above, an open box's near walls hide its floor, and the depth step along
    their top cuts them from the far walls, which they meet at the corners only: one colour,
    convex together, they are one object (MergeConfig.wall_border_px). Measured share of the
    box's visible pixels in its best mask on these seeds: 0.77 and 0.62 (the floor, at table
    height, stays with the table), 0.39 and 0.32 with the walls apart."""
    from warpgrasp import synthetic

    rng = np.random.default_rng([seed, 42])
    objects = synthetic.place_objects(["open_box", "bottle"], rng, area=0.35)
    centre = (objects[0].pose[:2, 3] + objects[1].pose[:2, 3]) / 2
    camera = synthetic.orbit_camera(centre, 0.9, 50.0, rng.uniform(0, 2 * np.pi))
    scene = synthetic.render(objects, synthetic.D435_640, camera, rng, method="raycast")
    masks = segment_clutter(scene.frame).masks
    box, bottle = scene.masks == 0, scene.masks == 1
    assert max((m & box).sum() / box.sum() for m in masks) > 0.5
    # ... and the bottle beside it is not taken in
    assert all((m & bottle).sum() < 0.1 * bottle.sum() for m in masks if (m & box).sum() > 0)
