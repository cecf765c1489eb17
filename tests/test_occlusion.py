"""The occlusion cue on a drawn scene: a box lying behind a standing box shows as two pieces
either side of it, and they are joined; pieces whose tops differ, or whose middle object is
behind them rather than in front, or that nothing lies between, are not."""

from __future__ import annotations

import numpy as np
import pytest

from warpgrasp.pipelines.segmentation.occlusion import join_occluded

H, W = 120, 160


def scene(front_z: float = 0.6, right_top: float = 0.05, gap: bool = True, front_base: float = 0.0):  # type: ignore[no-untyped-def]
    """Left and right pieces of a box at 0.8 m (tops at 5 cm), a standing box between them at
    ``front_z``; planar = pixel position in metres (1 px = 2 mm)."""
    left = np.zeros((H, W), bool)
    right = np.zeros((H, W), bool)
    front = np.zeros((H, W), bool)
    left[40:70, 20:60] = True
    right[40:70, 100:140] = True
    front[20:100, 60:100] = True
    if not gap:  # the right piece reaches the left one under the front box
        right[70:75, 20:140] = True
    z = np.full((H, W), np.nan)
    z[left | right] = 0.8
    z[front] = front_z
    points = np.dstack([np.zeros((H, W)), np.zeros((H, W)), z])
    height = np.full((H, W), np.nan)
    height[left] = 0.05
    height[right] = right_top
    height[20:100, 60:100] = np.linspace(0.15, front_base, 80)[:, None]  # its base at the bottom
    yy, xx = np.mgrid[0:H, 0:W] * 0.002
    planar = np.dstack([xx, yy])
    color = np.zeros((H, W, 3), np.uint8)
    color[left | right] = (200, 120, 40)
    color[front] = (40, 60, 200)
    return [front, left, right], points, height, planar, color


def test_the_two_pieces_of_a_hidden_box_are_joined() -> None:
    masks, points, height, planar, color = scene()
    out = join_occluded(masks, points, height, planar, color)
    assert len(out) == 2
    assert any((m == (masks[1] | masks[2])).all() for m in out)
    assert any((m == masks[0]).all() for m in out)
    assert [int(m.sum()) for m in out] == sorted((int(m.sum()) for m in out), reverse=True)


@pytest.mark.parametrize(
    "change, why",
    [
        ({"right_top": 0.08}, "tops 3 cm apart: two objects"),
        ({"front_z": 0.9}, "the middle object is behind the pieces, not hiding them"),
        ({"front_z": 0.79}, "the middle object is level with them, not in front"),
        ({"front_base": 0.05}, "the middle object stands on one of them"),
    ],
)
def test_pieces_that_are_not_one_hidden_object_stay_apart(change, why) -> None:  # type: ignore[no-untyped-def]
    masks, points, height, planar, color = scene(**change)
    assert len(join_occluded(masks, points, height, planar, color)) == 3, why


def test_touching_pieces_are_left_to_the_merging_stage() -> None:
    masks, points, height, planar, color = scene(gap=False)
    assert len(join_occluded(masks, points, height, planar, color)) == 3


def test_a_missing_depth_border_is_looked_past() -> None:
    """The occluder's shadow: no depth in the first pixels of a piece beside it."""
    masks, points, height, planar, color = scene()
    points[40:70, 58:60, 2] = np.nan
    points[40:70, 100:102, 2] = np.nan
    assert len(join_occluded(masks, points, height, planar, color)) == 2
