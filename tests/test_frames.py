"""Frames: saved-frame round trips, back-projection by hand, and a named error for every
malformed input."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from warpgrasp.frames import (
    CameraIntrinsics,
    FrameError,
    RGBDFrame,
    decode_color,
    decode_depth,
    encode_png,
)
from warpgrasp.pipelines.clouds import backproject

CAM = CameraIntrinsics(8, 6, 10.0, 12.0, 4.0, 3.0, 0.001)


def small_frame() -> RGBDFrame:
    color = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
    depth = np.full((6, 8), 1000, dtype=np.uint16)
    depth[0, 0] = 0
    return RGBDFrame(color, depth, CAM, frame_id="f")


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    frame = small_frame()
    cam = CameraIntrinsics(
        8, 6, 10.0, 12.0, 4.0, 3.0, 0.001, extrinsics=np.eye(4), serial="123", timestamp=1.5
    )
    frame = RGBDFrame(frame.color, frame.depth, cam)
    folder = frame.save(tmp_path / "f0")
    back = RGBDFrame.load(folder)
    np.testing.assert_array_equal(back.color, frame.color)
    np.testing.assert_array_equal(back.depth, frame.depth)
    assert back.camera.serial == "123" and back.camera.timestamp == 1.5
    np.testing.assert_array_equal(back.camera.extrinsics, np.eye(4))
    assert back.frame_id == "f0"
    assert not list(folder.glob("*.partial"))


def test_backprojection_matches_hand_computed_points() -> None:
    depth = np.zeros((6, 8), dtype=np.float32)
    depth[3, 4] = 1.0  # the principal point: straight ahead
    depth[0, 6] = 2.0  # u=6, v=0: x = (6-4)*2/10 = 0.4, y = (0-3)*2/12 = -0.5
    pts, idx = backproject(depth, CAM)
    order = np.argsort(idx)
    np.testing.assert_allclose(pts[order], [[0.4, -0.5, 2.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(idx[order], [6, 3 * 8 + 4])
    mask = np.zeros((6, 8), dtype=bool)
    mask[3, 4] = True
    pts, _ = backproject(depth, CAM, mask)
    np.testing.assert_allclose(pts, [[0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"fx": -5.0}, "camera.fx"),
        ({"fx": 1e9}, "camera.fx"),
        ({"cx": 1e5}, "camera.cx"),
        ({"width": 0}, "camera.width"),
        ({"width": 7.5}, "camera.width"),
        ({"depth_scale": 5.0}, "camera.depth_scale"),
        ({"fy": float("nan")}, "camera.fy"),
        ({"extrinsics": [[1, 0, 0], [0, 1, 0]]}, "camera.extrinsics"),
        ({"extrinsics": (np.eye(4) * 2).tolist()}, "camera.extrinsics"),
        ({"typo_key": 1}, "camera"),
    ],
)
def test_bad_intrinsics_name_the_field(change: dict, field: str) -> None:
    data = {**CAM.to_json(), **change}
    with pytest.raises(FrameError) as info:
        CameraIntrinsics.from_json(data)
    assert info.value.field == field


def test_missing_camera_keys_and_bad_json() -> None:
    with pytest.raises(FrameError, match="missing fx"):
        CameraIntrinsics.from_json({k: v for k, v in CAM.to_json().items() if k != "fx"})
    with pytest.raises(FrameError, match="not valid JSON"):
        CameraIntrinsics.from_json("{oops")
    with pytest.raises(FrameError, match="JSON object"):
        CameraIntrinsics.from_json("[1, 2]")


def test_frame_consistency_errors() -> None:
    f = small_frame()
    with pytest.raises(FrameError, match="aligned to color") as e:
        RGBDFrame(f.color, f.depth[:5], f.camera)
    assert e.value.field == "depth"
    with pytest.raises(FrameError) as e:
        RGBDFrame(f.color, f.depth.astype(np.uint8), f.camera)
    assert e.value.field == "depth"
    with pytest.raises(FrameError, match="says 9x6"):
        RGBDFrame(f.color, f.depth, CameraIntrinsics(9, 6, 10.0, 12.0, 4.0, 3.0))
    with pytest.raises(FrameError, match="all zero"):
        RGBDFrame(f.color, np.zeros_like(f.depth), f.camera)


def test_decoders_reject_what_they_cannot_use() -> None:
    rgb = np.zeros((4, 5, 3), dtype=np.uint8)
    assert decode_color(encode_png(rgb)).shape == (4, 5, 3)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG")
    assert decode_color(buf.getvalue()).shape == (4, 5, 3)
    depth16 = np.arange(20, dtype=np.uint16).reshape(4, 5) * 1000
    np.testing.assert_array_equal(decode_depth(encode_png(depth16)), depth16)
    with pytest.raises(FrameError, match="16-bit") as e:
        decode_depth(encode_png(depth16.astype(np.uint8)))  # 8-bit depth
    assert e.value.field == "depth"
    with pytest.raises(FrameError, match="must be a 16-bit PNG"):
        decode_depth(buf.getvalue())  # JPEG depth
    with pytest.raises(FrameError, match="empty"):
        decode_color(b"")
    png = encode_png(rgb)
    with pytest.raises(FrameError, match="not a readable image"):
        decode_color(png[: len(png) // 2])  # truncated
    with pytest.raises(FrameError, match="not a readable image"):
        decode_depth(b"\x89PNG\r\n\x1a\n garbage")


def test_missing_files_in_a_saved_frame(tmp_path: Path) -> None:
    folder = small_frame().save(tmp_path / "f")
    (folder / "depth.png").unlink()
    with pytest.raises(FrameError, match="missing file") as e:
        RGBDFrame.load(folder)
    assert e.value.field == "depth"
    with pytest.raises(FrameError, match="folder not found"):
        RGBDFrame.load(tmp_path / "nope")


VALID_CAMERA = {
    "width": 640,
    "height": 480,
    "fx": 615.0,
    "fy": 615.0,
    "cx": 320.0,
    "cy": 240.0,
    "depth_scale": 0.001,
    "extrinsics": np.eye(4).tolist(),
}
JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-10, 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
    st.lists(st.floats(), max_size=4),
)


def test_arbitrary_camera_json_is_accepted_exactly_or_refused_by_name() -> None:
    """A valid camera.json with any of its fields dropped or replaced by junk (and maybe an
    unknown key): either refused with a FrameError naming the camera, or accepted with every
    given value kept and sane. Both outcomes must occur, or the test tested nothing."""
    outcomes: list[str] = []

    @settings(max_examples=150, deadline=None)
    @given(
        st.fixed_dictionaries(
            {},
            optional={
                k: st.one_of(st.just(v), JUNK) if k != "extrinsics" else JUNK
                for k, v in VALID_CAMERA.items()
            }
            | {"typo": JUNK},
        ),
        st.sets(st.sampled_from(sorted(VALID_CAMERA)), max_size=3),
    )
    def check(changes: dict, dropped: set) -> None:
        data = {**VALID_CAMERA, **changes}
        for k in dropped:
            data.pop(k, None)
        try:
            cam = CameraIntrinsics.from_json(json.dumps(data))
        except FrameError as exc:
            assert exc.field.startswith("camera"), exc.field
            outcomes.append("refused")
            return
        outcomes.append("accepted")
        assert "typo" not in data  # unknown keys are refused, to catch typos
        for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale"):
            assert getattr(cam, k) == data[k]
        assert 0 < cam.fx < 1e5 and cam.width >= 1 and np.isfinite([cam.cx, cam.cy]).all()
        ext = data.get("extrinsics")
        assert (cam.extrinsics is None) == (ext is None)

    check()
    assert {"accepted", "refused"} <= set(outcomes), outcomes.count("accepted")
    assert outcomes.count("accepted") >= 3  # measured: 9-19 of 150 over three runs


@settings(max_examples=40, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_crash_the_decoders(data: bytes) -> None:
    for decode in (decode_color, decode_depth):
        try:
            decode(data)
        except FrameError:
            pass
