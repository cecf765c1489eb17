"""Naming cues from the observed cloud (pipelines/evidence.py): an open top, a round
footprint, a size robust to flying pixels; and the shape stage ruling categories out with them."""

from __future__ import annotations

import numpy as np
import pytest

from warpgrasp.models.shape import procedural
from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines import shape as shape_stage
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.evidence import (
    OPEN_INSIDE,
    inside_share,
    observed_size,
    round_footprint_ruled_out,
)
from warpgrasp.pipelines.shape import ShapeStage, ruled_out_by_shape

UP = np.array([0.0, 0.0, 1.0])


def seen_from_above(category: str, seed: int, elevation_deg: float) -> tuple[np.ndarray, float]:
    """A held-out instance's partial view in a camera frame whose axes are the table's (z up),
    the camera at the origin looking down at ``elevation_deg``; and the plane's offset d (the
    camera's height above the table)."""
    mesh = procedural.generate(category, procedural.HELD_OUT_SEED_START + seed)
    rng = np.random.default_rng(seed)
    az, el = rng.uniform(0, 2 * np.pi), np.radians(elevation_deg)
    view = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    pts = procedural.partial_view(mesh, 3000, rng, view)
    camera = mesh.bounds.mean(0) - view * (0.6 + np.linalg.norm(mesh.extents))
    return pts - camera, float(camera[2] - mesh.bounds[0, 2])


@pytest.mark.slow
@pytest.mark.parametrize("category", ["bowl", "open_box", "can", "box", "bottle"])
def test_the_inside_of_an_open_object_is_seen_and_a_closed_one_shows_none(category) -> None:
    """At 45 degrees down, measured over six held-out instances each: bowls 0.70-0.77, open
    boxes 0.31-0.48; cans, boxes and bottles at most 0.14."""
    shares = [
        inside_share(p, UP, d) for p, d in (seen_from_above(category, s, 45) for s in range(6))
    ]
    assert all(v is not None for v in shares)
    if category in ("bowl", "open_box"):
        assert min(shares) > OPEN_INSIDE
    else:
        assert max(shares) < OPEN_INSIDE * 0.85


def test_no_inside_is_claimed_where_the_camera_cannot_look_down_on_the_top() -> None:
    pts, d = seen_from_above("bowl", 0, 45.0)
    level = pts - [0.0, 0.0, pts[:, 2].max() - 0.01]  # the same view, the top 1 cm above the camera
    assert inside_share(level, UP, d) is None


def test_size_ignores_a_few_flying_pixels_and_the_footprint_tells_round_from_long() -> None:
    rng = np.random.default_rng(0)
    can = np.column_stack(
        [
            0.035 * np.cos(t := rng.uniform(0, 2 * np.pi, 3000)),
            0.035 * np.sin(t),
            rng.uniform(0, 0.12, 3000),
        ]
    )
    stray = np.array([0.12, 0.0, 0.06]) + rng.normal(0, 0.003, (30, 3))
    height, width = observed_size(np.vstack([can, stray]), UP, 0.0)
    assert height == pytest.approx(0.12, abs=0.005)
    assert width == pytest.approx(0.07, abs=0.005)  # not the 0.155 m the stray points span
    assert not round_footprint_ruled_out(can, UP)
    half = can[can[:, 1] < 0]  # half a cylinder, as a camera sees it: 2:1
    assert not round_footprint_ruled_out(half, UP)
    tray = rng.uniform([-0.07, -0.025, 0.0], [0.07, 0.025, 0.07], (3000, 3))  # 14 x 5 cm
    assert round_footprint_ruled_out(tray, UP)


def test_bowls_plates_and_cups_are_told_apart_by_their_proportions() -> None:
    """A 4.5 cm bowl is no plate, a 2.2 cm plate no bowl, and a small 12 x 4.9 cm bowl (the
    household one) neither a cup nor a mug; a 9 x 8 cm cup and a mug with its handle stay."""
    stage = ShapeStage({c: load_model(c) for c in ("bowl", "plate", "cup", "mug")})
    assert stage.plausible("bowl", (0.045, 0.15)) and not stage.plausible("plate", (0.045, 0.15))
    assert stage.plausible("plate", (0.022, 0.24)) and not stage.plausible("bowl", (0.022, 0.24))
    small_bowl = (0.049, 0.12)
    assert stage.plausible("bowl", small_bowl)
    assert not stage.plausible("cup", small_bowl) and not stage.plausible("mug", small_bowl)
    assert stage.plausible("cup", (0.09, 0.08)) and stage.plausible("mug", (0.081, 0.117))


class Recorder:
    """Stands in for fit_batch: records which categories were tried, fits none well."""

    def __init__(self, stage: ShapeStage):
        self.names = {id(f): n for n, f in stage.fitters.items()}
        self.tried: set[str] = set()

    def __call__(
        self, fitters, clouds, up, config, init=None, free_space=None, rivals=None, support=None
    ):
        from types import SimpleNamespace

        self.tried |= {self.names[id(f)] for f in fitters}
        return [SimpleNamespace(observed_chamfer_m=0.009) for _ in fitters]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("category", "ruled_out"), [("bowl", {"can", "box", "bottle"}), ("can", set())]
)
def test_naming_does_not_try_a_closed_category_on_an_object_whose_inside_is_seen(
    monkeypatch, category, ruled_out
) -> None:
    stage = ShapeStage({c: load_model(c) for c in ("bowl", "can", "box", "bottle", "mug")})
    rec = Recorder(stage)
    monkeypatch.setattr(shape_stage, "fit_batch", rec)
    pts, d = seen_from_above(category, 0, 45.0)
    stage.shape_many([ObjectCloud(pts, np.zeros((2, 2), bool), (0, 0, 1, 1))], UP, d)
    assert rec.tried and not (rec.tried & ruled_out)
    if not ruled_out:
        assert "can" in rec.tried


def _frame_with(depth_mm: np.ndarray):
    from warpgrasp.frames import RGBDFrame
    from warpgrasp.synthetic import D435_640

    color = np.zeros((*depth_mm.shape, 3), np.uint8)
    return RGBDFrame(color, depth_mm.astype(np.uint16), D435_640)


def test_an_outline_bordered_by_a_nearer_object_or_the_image_edge_is_not_the_objects() -> None:
    from warpgrasp.pipelines.clouds import hidden_share

    depth = np.full((480, 640), 1000, np.uint16)  # the table, 1 m away
    mask = np.zeros((480, 640), bool)
    mask[200:260, 300:360] = True  # the object, 0.8 m away
    depth[mask] = 800
    pts = np.column_stack([np.zeros((10, 2)), np.full(10, 0.8)])
    assert hidden_share(_frame_with(depth), mask, pts) == 0.0
    nearer = depth.copy()
    nearer[190:270, 362:420] = 600  # something nearer right of it: its right side is not its own
    share = hidden_share(_frame_with(nearer), mask, pts)
    assert 0.15 < share < 0.35  # about a quarter of the ring
    edge = np.zeros_like(mask)
    edge[440:480, 300:360] = True  # cut by the image's bottom edge
    assert hidden_share(_frame_with(depth), edge, pts) > 0.15


def _plane_depth_m(plane, above_m: float = 0.0) -> np.ndarray:
    """(480, 640) depth in metres of the surface ``above_m`` over ``plane``, per pixel."""
    from warpgrasp.synthetic import D435_640 as cam

    v, u = np.mgrid[0:480, 0:640]
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    return -(plane.offset - above_m) / (rays @ plane.normal)


def _table_seen_from_above(bar_mm: float = 15.0, elevation_deg: float = 25.0):
    """A table seen from ``elevation_deg`` above, 1 m away at the image centre (as tabletop_07,
    REAL), with a bar lying on it along the view (150 x 20 px, ``bar_mm`` tall): the depth
    (mm), the bar's mask, its points (camera frame, metres) and the table's plane."""
    from warpgrasp.pipelines.tabletop import SupportPlane
    from warpgrasp.synthetic import D435_640 as cam

    e = np.radians(elevation_deg)
    normal = np.array([0.0, -np.cos(e), -np.sin(e)])  # up: towards the camera and image up
    offset = float(np.sin(e))  # the centre ray meets the table at z = 1 m
    v, u = np.mgrid[0:480, 0:640]
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    along = rays @ normal  # (H, W)
    table_z = -offset / along
    mask = np.zeros((480, 640), bool)
    mask[200:350, 310:330] = True
    bar_z = -(offset - bar_mm / 1000.0) / along  # its top, bar_mm above the table
    depth_m = np.where(mask, bar_z, table_z)
    pts = rays[mask] * depth_m[mask][:, None]
    plane = SupportPlane(normal, float(offset), inliers=int((~mask).sum()))
    return np.round(depth_m * 1000).astype(np.uint16), mask, pts, plane


def test_the_table_in_front_of_an_object_lying_on_it_hides_none_of_its_outline() -> None:
    from warpgrasp.pipelines.clouds import hidden_share, on_table

    depth, mask, pts, plane = _table_seen_from_above()
    frame = _frame_with(depth)
    v, u = np.mgrid[0:480, 0:640]
    table = on_table(frame, plane, v, u, frame.depth_m)
    assert table[~mask].mean() > 0.99 and not table[mask].any()  # the 15 mm bar is no table
    assert hidden_share(frame, mask, pts, plane=plane) == 0.0
    # a 5 mm bar seen from 15 degrees: the table just below its near end is more than 1 cm
    # nearer than its near side (the 5th percentile of its depth), and without the plane it
    # was taken for an occluder (measured 0.065 of the outline)
    depth, mask, pts, plane = _table_seen_from_above(bar_mm=5.0, elevation_deg=15.0)
    frame = _frame_with(depth)
    assert hidden_share(frame, mask, pts) > 0.03
    assert hidden_share(frame, mask, pts, plane=plane) == 0.0
    assert hidden_share(frame, mask, pts, plane=plane) == 0.0
    # a real occluder, 5 cm above the table in front of the bar, still hides its near end
    nearer = depth.copy()
    block = np.zeros_like(mask)
    block[352:380, 290:350] = True
    nearer[block] = np.round(_plane_depth_m(plane, 0.05)[block] * 1000).astype(np.uint16)
    assert hidden_share(_frame_with(nearer), mask, pts, plane=plane) > 0.05


def test_a_fit_may_not_spread_over_the_table_in_front_of_an_object() -> None:
    from warpgrasp.pipelines.clouds import free_space

    depth, mask, pts, plane = _table_seen_from_above()
    frame = _frame_with(depth)
    in_front = (370, 320)  # (row, col): the table 20 px below the bar's near end
    without = free_space(frame, mask, pts)
    with_plane = free_space(frame, mask, pts, plane=plane)
    row, col = in_front
    assert without.dist_px[row - without.y0, col - without.x0] == 0.0  # allowed: "an occluder"
    # forbidden: 20 px from the bar, less its 3 px dilation
    assert with_plane.dist_px[row - with_plane.y0, col - with_plane.x0] >= 15.0
    # the bar's own pixels are allowed either way
    assert with_plane.dist_px[275 - with_plane.y0, 320 - with_plane.x0] == 0.0


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_markers_lying_on_the_table_are_in_full_view(shared_data) -> None:
    """The markers lying alone on tabletop_06 and _07 (REAL): the table in front of them hid
    11% and 25% of their outlines before it stopped counting as an occluder (measured); now
    none, so their elongated footprints rule the round categories out (tabletop_06's first
    was named a plate)."""
    import json

    from warpgrasp.frames import RGBDFrame
    from warpgrasp.pipelines.clouds import hidden_share
    from warpgrasp.pipelines.perception import Perception

    ann = json.loads((shared_data / "annotations.json").read_text())
    perception = Perception()
    before = []
    for name in ("tabletop_06", "tabletop_07"):
        frame = RGBDFrame.load(shared_data / "frames" / name)
        seen = perception(frame)
        for o in (o for o in ann[name] if o["what"] == "marker lying"):
            x, y = o["xy"]
            obj = next(c for c in seen.objects if c.mask[y, x])
            assert obj.hidden <= 0.02, (name, o["xy"], obj.hidden)
            before.append(hidden_share(frame, obj.mask, obj.points))  # without the plane
            if name == "tabletop_06" and o["xy"] == [160, 215]:
                assert "plate" in ruled_out_by_shape(obj, seen.plane.normal, seen.plane.offset)
    assert sorted(before)[-2] > 0.08, before  # two of the three were "hidden" without it
