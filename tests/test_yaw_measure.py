"""The grasp benchmark's yaw error: read off the meshes, so a scanned mug whose handle points
wherever its scan put it is measured like a procedural one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from bench.grasp_success import heading_deg, yaw_error_deg
from warpgrasp.models.shape import procedural


def turned(mesh: trimesh.Trimesh, deg: float) -> trimesh.Trimesh:
    return mesh.copy().apply_transform(
        trimesh.transformations.rotation_matrix(np.radians(deg), [0, 0, 1])
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_procedural_mugs_handle_points_along_x(seed: int) -> None:
    mug = procedural.generate("mug", seed)
    for deg in (0.0, 75.0, -120.0):
        got = heading_deg(turned(mug, deg), "mug")
        assert (
            abs((got - deg + 180.0) % 360.0 - 180.0) < 3.0
        )  # measured: at most 1.2 degrees (12 mugs, 4 turns)


def test_a_turned_mug_is_off_by_its_turn_and_a_box_by_its_turn_modulo_a_half_turn() -> None:
    mug = procedural.generate("mug", 3)
    assert yaw_error_deg(turned(mug, 40.0), mug, "mug") == pytest.approx(40.0, abs=3.0)
    assert yaw_error_deg(turned(mug, 180.0), mug, "mug") == pytest.approx(180.0, abs=3.0)
    box = trimesh.creation.box(extents=[0.2, 0.1, 0.05])
    assert yaw_error_deg(turned(box, 30.0), box, "box") == pytest.approx(30.0, abs=1.0)
    assert yaw_error_deg(turned(box, 180.0), box, "box") == pytest.approx(0.0, abs=1.0)


@pytest.mark.shared_data
def test_a_scanned_mug_is_measured_by_its_handle_not_its_scan_frame(shared_data: Path) -> None:
    scan = trimesh.load(shared_data / "meshes" / "household" / "mug.ply", force="mesh")
    # the scan's handle points wherever the scan put it; turned copies are off by the turn
    for deg in (25.0, 110.0):
        assert yaw_error_deg(turned(scan, deg), scan, "mug") == pytest.approx(deg, abs=3.0)
    # and a procedural mug turned to face where the scan's handle faces reads 0
    mug = procedural.generate("mug", 0)
    facing = turned(mug, heading_deg(scan, "mug"))
    assert yaw_error_deg(facing, scan, "mug") < 10.0


def test_a_handle_seen_from_its_side_is_in_view_and_one_behind_the_body_is_not() -> None:
    from bench.grasp_success import HANDLE_IN_VIEW, handle_seen

    mug = turned(procedural.generate("mug", 5), 60.0)  # its handle points 60 degrees from x
    rng = np.random.default_rng(0)
    toward = np.array([np.cos(np.radians(60.0)), np.sin(np.radians(60.0)), 0.0])
    side = np.cross([0.0, 0.0, 1.0], toward)
    down = np.array([0.0, 0.0, -0.6])
    looks = {
        "at the handle": down - toward,  # the camera on the handle's side
        "from the side": down + side,
        "from behind": down + toward,  # the body hides the handle
    }
    share = {
        k: handle_seen(mug, procedural.partial_view(mug, 3000, rng, v)) for k, v in looks.items()
    }
    # measured: 0.56, 0.59 and 0.00 (3,000 points of a view: a share, not all, of the surface)
    assert share["at the handle"] > 0.35 and share["from the side"] > 0.35
    assert share["from behind"] < 0.05
    assert (
        min(share["at the handle"], share["from the side"]) >= HANDLE_IN_VIEW > share["from behind"]
    )
