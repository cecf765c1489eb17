"""The box-cropped mask operations give the whole-image result: the median of smooth_depth,
dilation and region growing, on random images (missing depth, masks at the image's edge)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from warpgrasp.pipelines.image_boxes import box_of
from warpgrasp.pipelines.segmentation.masks import dilate
from warpgrasp.pipelines.segmentation.proposals import grow_regions
from warpgrasp.pipelines.segmentation.surface import median_filter

seeds = st.integers(0, 2**31 - 1)


def blobs(rng: np.random.Generator, shape: tuple[int, int], count: int) -> np.ndarray:
    """``count`` random rectangles labelled 1..count (0 elsewhere), some cut by the edge."""
    labels = np.zeros(shape, dtype=np.int32)
    h, w = shape
    for k in range(1, count + 1):
        y, x = rng.integers(-3, h), rng.integers(-3, w)
        labels[
            max(0, y) : max(0, y + rng.integers(1, 12)), max(0, x) : max(0, x + rng.integers(1, 12))
        ] = k
    return labels


@settings(max_examples=60, deadline=None)
@given(seeds, st.sampled_from([1, 3, 5, 7]), st.integers(8, 40), st.integers(8, 40))
def test_median_filter_is_ndimages(seed: int, size: int, h: int, w: int) -> None:
    rng = np.random.default_rng(seed)
    image = rng.random((h, w)).astype(np.float32)
    image[rng.random((h, w)) < 0.2] = 0.0  # missing depth
    image[rng.random((h, w)) < 0.1] = 5.0  # ties
    np.testing.assert_array_equal(median_filter(image, size), ndimage.median_filter(image, size))


def test_median_filter_falls_back_where_the_window_does_not_fit() -> None:
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    for size in (4, 5):  # even, and wider than the image
        np.testing.assert_array_equal(
            median_filter(image, size), ndimage.median_filter(image, size)
        )


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(0, 9))
def test_dilate_is_binary_dilation_of_the_whole_image(seed: int, iterations: int) -> None:
    rng = np.random.default_rng(seed)
    mask = blobs(rng, (30, 45), int(rng.integers(0, 4))) > 0
    expected = ndimage.binary_dilation(mask, iterations=iterations) if iterations else mask
    np.testing.assert_array_equal(dilate(mask, iterations), expected)


def test_box_of_is_the_masks_bounds_widened_and_clipped() -> None:
    mask = np.zeros((10, 20), dtype=bool)
    mask[2:5, 17:19] = True
    assert box_of(mask) == (slice(2, 5), slice(17, 19))
    assert box_of(mask, 3) == (slice(0, 8), slice(14, 20))


def whole_image_grow(labels: np.ndarray, into: np.ndarray, max_px: float) -> np.ndarray:
    """grow_regions as it was, on the whole image: the reference."""
    if not labels.any():
        return labels
    dist, (iy, ix) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    take = (labels == 0) & into & (dist <= max_px)
    return np.where(take, labels[iy, ix], labels).astype(np.int32)


@settings(max_examples=60, deadline=None)
@given(seeds, st.sampled_from([0.0, 1.5, 4.0, 11.0, np.inf]))
def test_grow_regions_in_the_box_is_the_whole_image_growth(seed: int, max_px: float) -> None:
    rng = np.random.default_rng(seed)
    labels = blobs(rng, (40, 60), int(rng.integers(0, 5)))
    into = rng.random((40, 60)) < 0.6  # scattered, as missing depth is
    got = grow_regions(labels, into, max_px)
    np.testing.assert_array_equal(got, whole_image_grow(labels, into, max_px))
    assert got is not labels or not labels.any()
