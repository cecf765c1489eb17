"""The table a mask spreads onto at its rim goes back to the table; the object keeps its own
base, its upper parts and its inside, whatever their colour."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.segmentation import ClutterConfig, segment_clutter
from warpgrasp.pipelines.segmentation.metrics import (
    label_image,
    score_points,
    score_segmentation,
)
from warpgrasp.pipelines.segmentation.rims import RimConfig, trim_table_rims

TABLE_RGB = (185, 150, 110)  # wood
OBJECT_RGB = (60, 90, 200)  # a blue cup
NOISE_FLOOR = 0.006


def disc(shape: tuple[int, int], centre: tuple[int, int], radius: float) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius**2


def scene(seed: int = 0, halo_px: int = 6, object_rgb=OBJECT_RGB):
    """A cup seen from above on a table: its body stands 3-9 cm high, its own base is low and
    of its colour; the mask also holds a ring of the table, the stereo camera's fattened edge,
    raised 0.8-3 cm. Returns (colour, height, noise floor, the cup's pixels, its mask)."""
    rng = np.random.default_rng(seed)
    shape = (120, 140)
    cup = disc(shape, (60, 70), 30)
    mask = ndimage.binary_dilation(cup, iterations=halo_px)
    color = np.empty((*shape, 3))
    color[:] = TABLE_RGB
    color[cup] = object_rgb
    color = np.clip(color + rng.normal(0, 6, color.shape), 0, 255).astype(np.uint8)
    height = np.abs(rng.normal(0, 0.002, shape))
    dist = ndimage.distance_transform_edt(cup)
    height[cup] = np.where(dist[cup] > 4, rng.uniform(0.03, 0.09, cup.sum()), 0.005)
    halo = mask & ~cup
    height[halo] = rng.uniform(0.008, 0.03, halo.sum())
    return color, height, np.full(shape, NOISE_FLOOR), cup, mask


def test_the_table_ring_goes_back_and_the_cup_keeps_its_own_low_base() -> None:
    color, height, floor, cup, mask = scene()
    (trimmed,) = trim_table_rims([mask], color, height, floor)
    halo = mask & ~cup
    assert (trimmed & cup).sum() == cup.sum()  # every pixel of the cup stays, its base too
    assert (trimmed & halo).sum() <= 0.02 * halo.sum(), (trimmed & halo).sum()


def test_a_mask_that_holds_only_its_object_is_unchanged() -> None:
    color, height, floor, cup, _ = scene()
    (same,) = trim_table_rims([cup], color, height, floor)
    np.testing.assert_array_equal(same, cup)


def test_an_object_the_tables_colour_is_left_alone() -> None:
    color, height, floor, _, mask = scene(object_rgb=TABLE_RGB)
    (trimmed,) = trim_table_rims([mask], color, height, floor)
    np.testing.assert_array_equal(trimmed, mask)


def test_high_pixels_stay_whatever_their_colour() -> None:
    color, height, floor, cup, mask = scene()
    halo = mask & ~cup
    height[halo] = 0.06  # above RimConfig.low_m: the object's own upper parts
    (trimmed,) = trim_table_rims([mask], color, height, floor)
    np.testing.assert_array_equal(trimmed, mask)


def test_a_hole_in_the_mask_is_inside_the_object_not_its_outline() -> None:
    color, height, floor, cup, mask = scene()
    floor_px = disc(cup.shape, (60, 70), 12)
    hole = disc(cup.shape, (60, 70), 5)
    color[floor_px] = TABLE_RGB  # a wooden floor inside the cup, low, around missing depth
    height[floor_px] = 0.004
    height[hole] = np.nan
    with_hole = mask & ~hole
    (trimmed,) = trim_table_rims([with_hole], color, height, floor)
    assert (trimmed & floor_px).sum() == (with_hole & floor_px).sum()
    assert (trimmed & (mask & ~cup)).sum() <= 0.02 * (mask & ~cup).sum()


@pytest.mark.parametrize("seed", [0, 1])
def test_the_band_scales_with_the_image_and_a_wide_ring_is_trimmed_only_that_far(seed) -> None:
    """A ring wider than the band: only the band is judged, and the ring beyond it, kept, lends
    the object some of the table's colours (measured over four seeds: 9-33% of the band kept);
    at 1280 px wide the band is 20 px and takes the whole 16 px ring."""
    color, height, floor, cup, mask = scene(seed=seed, halo_px=16)
    cfg = RimConfig(band_px=10)
    (trimmed,) = trim_table_rims([mask], color, height, floor, cfg)
    dist_in = ndimage.distance_transform_cdt(mask, metric="taxicab")  # the band's distance
    band, beyond = mask & ~cup & (dist_in <= 10), mask & ~cup & (dist_in > 10)
    assert (trimmed & cup).sum() == cup.sum()
    assert (trimmed & band).sum() <= 0.6 * band.sum()  # most of the judged band: gone
    assert (trimmed & beyond).sum() == beyond.sum()  # deeper than the band: not judged
    (wide,) = trim_table_rims([mask], color, height, floor, cfg, px=2.0)  # 20 px at 1280
    assert (wide & ~cup).sum() <= 0.02 * (mask & ~cup).sum()


def test_no_masks_give_no_masks_and_the_result_is_seeded() -> None:
    color, height, floor, _, mask = scene()
    assert trim_table_rims([], color, height, floor) == []
    a = trim_table_rims([mask], color, height, floor, seed=3)[0]
    b = trim_table_rims([mask], color, height, floor, seed=3)[0]
    np.testing.assert_array_equal(a, b)


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_masks_lose_the_table_and_keep_their_objects(shared_data: Path) -> None:
    """OSD learn (real Kinect frames with ground truth): precision rises, recall barely moves;
    the annotated D435 frames: the same objects alone in their masks, none missed."""
    scenes = sorted((shared_data / "osd_learn").glob("*/labels.png"))[::5]
    before, after = [], []
    for lp in scenes:
        truth = np.array(Image.open(lp)).astype(np.int64)
        frame = RGBDFrame.load(lp.parent)
        for cfg, out in ((ClutterConfig(rims=None), before), (ClutterConfig(), after)):
            masks = segment_clutter(frame, cfg).masks
            out.append(score_segmentation(label_image(masks, truth.shape), truth))
    p0, p1 = (np.mean([s.precision for s in x]) for x in (before, after))
    r0, r1 = (np.mean([s.recall for s in x]) for x in (before, after))
    assert p1 - p0 >= 0.01, (p0, p1)  # measured 0.933 -> 0.957 on these 9 scenes
    assert r0 - r1 <= 0.03, (r0, r1)  # measured 0.960 -> 0.948
    ann = json.loads((shared_data / "annotations.json").read_text())
    for name in ("tabletop_06", "bin_sequence/000"):  # the most trimmed: 9% and 20% of pixels
        frame = RGBDFrame.load(shared_data / "frames" / name)
        points = [tuple(o["xy"]) for o in ann[name]]
        kept, trimmed = (
            score_points(segment_clutter(frame, cfg).masks, points)
            for cfg in (ClutterConfig(rims=None), ClutterConfig())
        )
        assert trimmed.alone_ids == kept.alone_ids and trimmed.missed == 0, name
