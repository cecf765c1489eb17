"""The support plane: the table, not the floor behind it or a bin's wall, whatever RANSAC draws."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.frames import RGBDFrame
from warpgrasp.pipelines.segmentation.surface import organised_points
from warpgrasp.pipelines.tabletop import TabletopConfig, find_support_plane

FX, W, H = 615.0, 640, 480
TABLE_HEIGHT_M = 0.75  # the table's top over the floor


def table_over_floor(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Points (P, 3, camera frame) a D435 sees of a small table 0.85 m away with the floor
    0.75 m under it filling the image around it (stereo noise growing with z²), the camera
    looking 45 degrees down; and the table's normal and offset (n·x + d = 0, camera side
    positive)."""
    tilt = np.deg2rad(45.0)
    # the camera's optical frame: x right, y down, z forward; "up" in the world is -y tilted
    up = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - W / 2) / FX, (v - H / 2) / FX, np.ones_like(u, float)], -1)
    table_d = 0.85 * np.sin(tilt)  # the camera stands this high over the table's plane
    t_table = table_d / np.maximum(-(rays @ up), 1e-9)  # distance along z to the table plane
    hit = t_table[..., None] * rays
    # the table's extent: 0.8 m x 0.5 m around the point the camera looks at
    centre = hit[H // 2, W // 2]
    along = np.cross(up, [1.0, 0.0, 0.0])  # away from the camera, along the table
    on_table = (np.abs((hit - centre) @ [1.0, 0.0, 0.0]) < 0.4) & (
        np.abs((hit - centre) @ along) < 0.25
    )
    t_floor = (table_d + TABLE_HEIGHT_M) / np.maximum(-(rays @ up), 1e-9)
    z = np.where(on_table, t_table, t_floor)
    z = z + rng.normal(0.0, 1.0, z.shape) * (0.001 + 0.004 * z**2)
    pts = (z[..., None] * rays).reshape(-1, 3)
    return pts[pts[:, 2] < 2.5], up, table_d


@pytest.mark.parametrize("seed", range(6))
def test_the_table_is_found_and_not_the_bigger_floor_behind_it(seed: int) -> None:
    # the floor holds most of the space the camera sees (most 1 cm voxels: it is far), the
    # table most of the image; a far floor also splits into slabs at RANSAC's threshold
    pts, up, table_d = table_over_floor(np.random.default_rng(seed))
    plane = find_support_plane(pts, replace(TabletopConfig(), seed=seed))
    assert plane is not None
    assert np.degrees(np.arccos(min(1.0, plane.normal @ up))) < 1.0
    # measured: 0.5-0.7 mm from the true table over the seeds (the floor is 750 mm away; the
    # search of before took it on 2 of these 6 draws)
    assert abs(plane.offset - table_d) < 0.002


@pytest.mark.shared_data
@pytest.mark.slow
@pytest.mark.parametrize("name", ["tabletop_06", "bin_sequence/000"])
def test_real_frames_get_the_same_table_from_every_draw(shared_data: Path, name: str) -> None:
    # before: 5 of 24 draws took tabletop_06's floor 2.3 m away, 9 of 24 the bin's wall
    frame = RGBDFrame.load(shared_data / "frames" / name)
    raw = organised_points(frame.depth_m, frame.camera).reshape(-1, 3)
    pts = raw[np.isfinite(raw[:, 2]) & (raw[:, 2] <= 2.5)]
    planes = [find_support_plane(pts, replace(TabletopConfig(), seed=s)) for s in range(8)]
    assert all(p is not None for p in planes)
    table = pts[np.abs(planes[0].height(pts)) < 0.01]
    assert len(table) > 20_000  # a table, not a sliver
    for p in planes[1:]:
        # measured: at most 3.1 mm at the 95th percentile over 24 draws
        assert np.percentile(np.abs(p.height(table) - planes[0].height(table)), 95) < 0.008


def test_searches_on_threads_find_the_plane_a_search_alone_finds() -> None:
    # replay's workers search frames at once: open3d's RANSAC, one generator for the process,
    # drew other planes then (a poor fit on them moved 8 mm)
    from concurrent.futures import ThreadPoolExecutor

    pts, _, _ = table_over_floor(np.random.default_rng(7))
    alone = find_support_plane(pts, TabletopConfig())
    assert alone is not None
    with ThreadPoolExecutor(4) as pool:
        planes = list(pool.map(lambda _: find_support_plane(pts, TabletopConfig()), range(8)))
    for p in planes:
        assert p is not None
        assert p.offset == alone.offset and np.array_equal(p.normal, alone.normal)
