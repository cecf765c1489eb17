"""RealSense recordings played back without a camera: every frame, in order, whatever the
consumer's pace; depth recorded by its own sensor comes back aligned to color."""

from __future__ import annotations

import time

import numpy as np
import pytest

from warpgrasp.clients.realsense import (
    RealSenseError,
    _pair_by_time,
    iter_recording,
    write_recording,
)
from warpgrasp.frames import CameraIntrinsics, RGBDFrame

try:
    import pyrealsense2  # noqa: F401

    HAVE_RS = True
except ImportError:
    HAVE_RS = False
needs_rs = pytest.mark.skipif(not HAVE_RS, reason="pip install 'warpgrasp[realsense]'")

CAMERA = CameraIntrinsics(width=320, height=240, fx=300.0, fy=300.0, cx=160.0, cy=120.0)


def step_frames(n: int) -> list[RGBDFrame]:
    """A wall at 0.8 m with a box face at 0.5 m whose left edge moves 10 px a frame, so that
    every frame differs from the others."""
    frames = []
    for i in range(n):
        depth = np.full((CAMERA.height, CAMERA.width), 800, np.uint16)
        depth[60:180, 100 + 10 * i : 200] = 500
        color = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
        color[..., 0] = 40 * i
        color[60:180, 100 + 10 * i : 200, 1] = 255
        frames.append(RGBDFrame(color, depth, CAMERA, f"s{i}"))
    return frames


@needs_rs
@pytest.mark.slow
def test_a_slow_consumer_still_gets_every_frame_in_order(tmp_path) -> None:
    frames = step_frames(4)
    rec = write_recording(frames, tmp_path / "steps.db3")
    got = []
    for frame in iter_recording(rec):
        got.append(frame)
        time.sleep(0.3)  # a replay fitting shapes is this slow or slower
    assert [f.frame_id for f in got] == [f"steps_{i:06d}" for i in range(4)]
    for want, have in zip(frames, got, strict=True):
        assert np.array_equal(want.depth, have.depth) and np.array_equal(want.color, have.color)
        assert have.camera.fx == pytest.approx(300.0) and have.camera.width == 320
        assert have.camera.depth_scale == pytest.approx(0.001)


@needs_rs
@pytest.mark.slow
def test_stopping_early_releases_the_recording(tmp_path) -> None:
    rec = write_recording(step_frames(3), tmp_path / "steps.db3")
    frames = iter_recording(rec)
    first = next(frames)
    frames.close()  # a consumer that stops after one frame: sensors stop, the file is freed
    assert first.frame_id == "steps_000000"
    assert [f.frame_id for f in iter_recording(rec)][-1] == "steps_000002"


@needs_rs
@pytest.mark.slow
def test_depth_from_its_own_sensor_comes_back_aligned_to_color(tmp_path) -> None:
    # the depth sensor 15 mm to the color camera's left: a point seen by it at x is at
    # x + 15 mm for the color camera, fx * 0.015 / z pixels further right
    depth_to_color = np.eye(4)
    depth_to_color[0, 3] = 0.015
    frames = step_frames(1)
    rec = write_recording(frames, tmp_path / "offset.db3", depth_to_color=depth_to_color)
    (played,) = list(iter_recording(rec))
    row = played.depth_m[120]
    face = np.flatnonzero(np.abs(row - 0.5) < 0.01)
    shift = CAMERA.fx * 0.015 / 0.5  # 9 px at the box face
    assert face[0] == pytest.approx(100 + shift, abs=1.0)
    assert face[-1] == pytest.approx(199 + shift, abs=1.0)
    wall = row[260:300]  # the wall moves 5.6 px: still at 0.8 m well right of the face
    assert np.allclose(wall, 0.8, atol=0.002)
    assert np.array_equal(played.color, frames[0].color)  # color is the reference: untouched
    with pytest.raises(RealSenseError, match="rigid transform"):
        write_recording(frames, tmp_path / "bad.db3", depth_to_color=2 * np.eye(4))
    assert not (tmp_path / "bad.db3").exists()


@needs_rs
def test_a_recording_that_is_not_one_is_refused(tmp_path) -> None:
    fake = tmp_path / "fake.db3"
    fake.write_bytes(b"not a recording")
    with pytest.raises(RealSenseError, match="cannot play"):
        list(iter_recording(fake))
    with pytest.raises(RealSenseError, match="not found"):
        list(iter_recording(tmp_path / "missing.db3"))
    (tmp_path / "frames.mp4").write_bytes(b"x")
    with pytest.raises(RealSenseError, match=r"\.bag or \.db3"):
        list(iter_recording(tmp_path / "frames.mp4"))


def test_depth_and_color_pair_by_timestamp_whatever_their_arrival_order() -> None:
    period = 1 / 30  # 33.3 ms
    # a D435's streams: color 5 ms after depth; the depth callback ran two frames ahead;
    # color frame 2 was never recorded, so depth frame 2 stays unpaired
    depth = [(True, 33.3 * i, f"d{i}") for i in range(5)]
    color = [(False, 33.3 * i + 5.0, f"c{i}") for i in range(5) if i != 2]
    arrivals = depth[:3] + color[:2] + depth[3:] + color[2:]
    assert list(_pair_by_time(arrivals, period)) == [
        ("d0", "c0"),
        ("d1", "c1"),
        ("d3", "c3"),
        ("d4", "c4"),
    ]
    # streams more than half a frame apart never pair
    far = [(True, 0.0, "d"), (False, 20.0, "c")]
    assert list(_pair_by_time(far, period)) == []
