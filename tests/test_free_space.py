"""Free space: where a frame shows an object's surface cannot be, and the fit term built on it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from warpgrasp.models.shape.free_space import FreeSpaceBatch
from warpgrasp.pipelines.perception import Perception
from warpgrasp.synthetic import tabletop_scene


def _penalty_mm(free, points: np.ndarray) -> np.ndarray:
    batch = FreeSpaceBatch([free])
    pts = torch.as_tensor(points, dtype=torch.float32)[None]
    return 1000.0 * batch.penalty(pts, torch.zeros(1, dtype=torch.long))[0].sqrt().numpy()


@pytest.mark.slow
def test_an_objects_own_points_are_allowed_and_points_seen_past_are_not() -> None:
    scene = tabletop_scene(["box"], seed=3, distance=0.7)
    res = Perception()(scene.frame)
    (obj,) = res.objects
    assert obj.free_space is not None
    own = obj.points[::10]
    assert np.percentile(_penalty_mm(obj.free_space, own), 95) < 1.0
    # the same points moved sideways (along the table, across the view) by the box's width
    # plus 3 cm: where the camera saw the table past the box, so about 3 cm of reach each
    side = np.cross(res.plane.normal, own.mean(0) / np.linalg.norm(own.mean(0)))
    side /= np.linalg.norm(side)
    shift = float(np.ptp(own @ side)) + 0.03
    reach = _penalty_mm(obj.free_space, own + shift * side)
    assert reach.min() > 15.0
    assert reach.max() < 1000.0 * shift + 10.0  # metric: no more than the move itself


def test_what_the_camera_did_not_see_is_allowed() -> None:
    scene = tabletop_scene(["mug"], seed=1, distance=0.7)
    (obj,) = Perception()(scene.frame).objects
    free = obj.free_space
    assert free is not None
    # far off the image, to the left: no pixel there, so no evidence against a surface
    z = float(np.median(obj.points[:, 2]))
    u_far = -(free.cx + 200.0)
    off_image = np.array([[u_far * z / free.fx, 0.0, z]])
    assert _penalty_mm(free, off_image)[0] == 0.0
    # behind the camera or at zero depth it does not blow up
    assert np.isfinite(_penalty_mm(free, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))).all()


@pytest.mark.slow
def test_a_batch_reads_each_clouds_own_crop_and_none_means_no_penalty() -> None:
    scene = tabletop_scene(["box", "bottle"], seed=5, distance=0.75)
    objs = Perception()(scene.frame).objects
    assert len(objs) == 2 and all(o.free_space is not None for o in objs)
    a, b = objs
    batch = FreeSpaceBatch([a.free_space, None, b.free_space])
    pts = torch.as_tensor(np.stack([a.points[:200], a.points[:200], a.points[:200]]))
    got = batch.penalty(pts.float(), torch.tensor([0, 1, 2])).sqrt() * 1000.0
    assert float(got[0].median()) < 1.0  # a's points in a's free space: allowed
    assert float(got[1].max()) == 0.0  # no free space: no penalty
    assert float(got[2].median()) > 5.0  # a's points where b's view saw past b


@pytest.mark.slow
def test_pairs_that_share_a_clouds_free_space_read_it_as_their_own_copy_would() -> None:
    """Naming gives one cloud's free space to every category tried on it: the batch keeps one
    crop for them, and each pair reads exactly what it would from a crop of its own."""
    from dataclasses import replace

    scene = tabletop_scene(["box", "bottle"], seed=5, distance=0.75)
    a, b = (o.free_space for o in Perception()(scene.frame).objects)
    assert a is not None and b is not None
    shared = FreeSpaceBatch([a, b, a, None, a])
    copies = FreeSpaceBatch([a, b, replace(a), None, replace(a)])
    assert len(shared.table) < len(copies.table)
    rng = np.random.default_rng(0)
    centre = np.array([0.0, 0.0, 0.75])
    pts = torch.as_tensor(centre + rng.normal(0.0, 0.08, (5, 300, 3)), dtype=torch.float32)
    owner = torch.arange(5)
    torch.testing.assert_close(shared.penalty(pts, owner), copies.penalty(pts, owner))
    assert float(shared.penalty(pts, owner)[[0, 2, 4]].max()) > 0.0  # the points do reach in


def test_the_penalty_is_the_bilinear_pixel_distance_in_metres() -> None:
    """Inside the crop the penalty is the crop's distance image, bilinear at the projection,
    times depth over focal length, squared (checked against scipy's interpolation)."""
    from scipy import ndimage

    from warpgrasp.models.shape.free_space import FreeSpace

    rng = np.random.default_rng(2)
    dist = rng.uniform(0.0, 30.0, (37, 53)).astype(np.float32)
    free = FreeSpace(dist, 100, 80, 600.0, 610.0, 320.0, 240.0, 640, 480)
    rows = rng.uniform(0.0, 36.0, 500)
    cols = rng.uniform(0.0, 52.0, 500)
    z = rng.uniform(0.3, 1.2, 500)
    u, v = cols + free.x0, rows + free.y0  # image pixels
    pts = np.stack([(u - free.cx) * z / free.fx, (v - free.cy) * z / free.fy, z], -1)
    want_px = ndimage.map_coordinates(dist.astype(np.float64), [rows, cols], order=1)
    want_m = want_px * z * 2.0 / (free.fx + free.fy)
    got_m = _penalty_mm(free, pts) / 1000.0
    np.testing.assert_allclose(got_m, want_m, rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_the_shape_benchs_rendered_view_sees_the_mug_where_it_is_and_the_wall_past_it() -> None:
    """bench/shape_fit's real-mug views: the cloud on the mug's surface, the whole mug inside
    the pixels its free space allows, the same mug moved past its silhouette not, and ``up``
    the mug's own axis in the camera's frame."""
    from bench.shape_fit import render_view
    from warpgrasp.models.shape.procedural import generate

    mesh = generate("mug", 10_001)
    cloud, full, up, free = render_view(mesh, "upright", np.random.default_rng(4))
    near = np.linalg.norm(cloud[:, None, :] - full[None, ::3], axis=-1).min(1)
    assert len(cloud) == 2000 and np.median(near) < 3.0e-3  # 1 mm noise, 3 mm sample spacing
    assert np.percentile(_penalty_mm(free, full), 99) < 1.0
    side = np.cross(up, full.mean(0) / np.linalg.norm(full.mean(0)))
    side /= np.linalg.norm(side)
    moved = full + (float(np.ptp(full @ side)) + 0.03) * side
    assert np.percentile(_penalty_mm(free, moved), 5) > 15.0
    assert abs(np.linalg.norm(up) - 1.0) < 1e-9
    assert abs(float(np.ptp(full @ up)) - mesh.extents[2]) < 2e-3


def test_the_penalty_gradient_is_the_penalty_s_derivative() -> None:
    """The fit steps on the hand-written gradient: it must match central differences of the
    penalty itself (float64, points across the crop, its border and past the image's edge)."""
    from warpgrasp.models.shape.free_space import FreeSpace

    rng = np.random.default_rng(5)
    dist = rng.uniform(0.0, 30.0, (37, 53)).astype(np.float32)
    free = FreeSpace(dist, 100, 80, 600.0, 610.0, 320.0, 240.0, 640, 480)
    batch = FreeSpaceBatch([free, None], torch.float64)
    # pixels from 30 left of the crop to past the image's right edge, depths 0.3-1.2 m
    u = rng.uniform(70.0, 700.0, (2, 400))
    v = rng.uniform(50.0, 160.0, (2, 400))
    z = rng.uniform(0.3, 1.2, (2, 400))
    pts = torch.as_tensor(np.stack([(u - 320.0) * z / 600.0, (v - 240.0) * z / 610.0, z], -1))
    owner = torch.tensor([0, 1])
    pen, grad = batch.penalty_and_gradient(pts, owner)
    assert pen.shape == (2, 400) and grad.shape == (2, 400, 3)
    assert float(pen[0].max()) > 0.0 and float(pen[1].abs().max()) == 0.0  # None: none
    assert float(grad[1].abs().max()) == 0.0
    h = 1e-10  # metres: a pixel is 0.5-2 mm, so few points lie this near a cell's edge (a kink)
    numeric = torch.zeros_like(grad)
    for axis in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[axis] = h
        ahead = batch.penalty(pts + step, owner)
        behind = batch.penalty(pts - step, owner)
        numeric[..., axis] = (ahead - behind) / (2 * h)
    assert float(grad[0].abs().max()) > 1e-3  # the crop's points do pull
    torch.testing.assert_close(grad, numeric, rtol=1e-4, atol=1e-9)
