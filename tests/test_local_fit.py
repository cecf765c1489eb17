"""The local alignment of a fit's contact region onto the observed cloud (placing/local_fit):
it recovers a small rigid offset of the region, and leaves the fit alone where the region is
out of view."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from warpgrasp.models.grasping.kabsch import kabsch
from warpgrasp.models.placing.local_fit import MATCH_M, MIN_MATCHES, align_region, icp
from warpgrasp.models.shape.rotations import axis_angle
from warpgrasp.models.zoo import load_model


@pytest.fixture(scope="module")
def mug_points() -> tuple[np.ndarray, np.ndarray]:
    """The mug model's mean shape (N, 3) and the indices of its rim's points (the top 2 cm)."""
    pts = load_model("mug").instance_points()
    return pts, np.flatnonzero(pts[:, 2] > pts[:, 2].max() - 0.02)


def _moved(points: np.ndarray, rot: np.ndarray, shift) -> np.ndarray:
    return points @ rot.T + np.asarray(shift)


def _observed(pts: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """The mug turned 2 degrees and moved 4 mm, seen as 3,000 noisy points; and that motion."""
    rng = np.random.default_rng(seed)
    rot, shift = axis_angle([0.3, 0.2, 1.0], np.deg2rad(2.0)), [0.003, -0.002, 0.002]
    seen = _moved(pts, rot, shift) + rng.normal(scale=0.0005, size=pts.shape)
    return seen[rng.permutation(len(pts))[:3000]], rot, shift


def test_a_small_offset_of_the_region_is_recovered(mug_points) -> None:
    pts, rim = mug_points
    observed, rot, shift = _observed(pts)
    t = align_region(pts, rim, observed)
    err_mm = 1000 * np.linalg.norm(
        _moved(pts[rim], t[:3, :3], t[:3, 3]) - _moved(pts[rim], rot, shift), axis=1
    )
    before_mm = 1000 * np.linalg.norm(pts[rim] - _moved(pts[rim], rot, shift), axis=1)
    assert np.median(before_mm) > 3.0
    # measured: median 0.7 mm, max 1.4 (from 4.5 before the alignment; 0.7-1.6 and 0.9-1.8 on
    # noise seeds 0-3: ten point-to-point steps do not quite converge)
    assert np.median(err_mm) < 1.5 and err_mm.max() < 3.0


def test_out_of_view_the_fit_is_left_alone(mug_points) -> None:
    pts, rim = mug_points
    low = pts[pts[:, 2] < np.median(pts[:, 2])]  # only the mug's lower half was seen
    np.testing.assert_array_equal(align_region(pts, rim, low), np.eye(4))
    far = pts + np.array([0.1, 0.0, 0.0])  # the observed mug 10 cm away: nothing within reach
    np.testing.assert_array_equal(align_region(pts, rim, far), np.eye(4))
    np.testing.assert_array_equal(align_region(pts, rim, np.zeros((0, 3))), np.eye(4))


def _plain_icp(region: np.ndarray, observed: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Point-to-point ICP written out: nearest observed point within MATCH_M, Kabsch, repeat."""
    tree, total, moved = cKDTree(observed), np.eye(4), region
    for _ in range(iterations):
        dist, idx = tree.query(moved, distance_upper_bound=MATCH_M)
        ok = np.isfinite(dist)
        if ok.sum() < MIN_MATCHES:
            break
        step = kabsch(moved[ok], observed[idx[ok]])
        moved, total = moved @ step[:3, :3].T + step[:3, 3], step @ total
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_icp_is_the_plain_point_to_point_loop(mug_points, seed) -> None:
    """open3d's ICP, as used, takes the plain loop's steps: the same transform to 1e-9 (5e-15
    measured on 69 bench regions), from a whole view and from the camera's side only."""
    pts, rim = mug_points
    observed, _, _ = _observed(pts, seed)
    region = pts[rim][::3]
    np.testing.assert_allclose(icp(region, observed), _plain_icp(region, observed), atol=1e-9)
    one_side = observed[observed[:, 0] > np.median(observed[:, 0])]
    np.testing.assert_allclose(icp(region, one_side), _plain_icp(region, one_side), atol=1e-9)
    assert not np.allclose(icp(region, one_side), np.eye(4))  # it did move
