"""The HTML view: what it draws (masks, boxes, meshes, grippers), that it is self-contained, and
that headless Chromium renders both the image and the 3-D canvas."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.live_server import live_server
from warpgrasp.cli import main
from warpgrasp.frames import encode_png
from warpgrasp.models.zoo import available, load_model
from warpgrasp.pipelines.predict import Pipeline
from warpgrasp.results import PredictOptions
from warpgrasp.synthetic import tabletop_scene
from warpgrasp.viewer import overlay_image, scene_traces, write_view

# runs the real pipeline on several frames (and, for some tests, servers and subprocesses)
pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="needs Debian's chromium (apt-get install chromium; make test does)"
)


@pytest.fixture(scope="module")
def predicted():
    scene = tabletop_scene(["mug", "box"], seed=5, distance=0.7)
    pipeline = Pipeline({n: load_model(n) for n in available()})
    result = pipeline.predict(
        scene.frame, PredictOptions(include_mask=True, classes=["mug", "box"])
    )
    assert len(result.objects) == 2
    return scene.frame, result


def test_overlay_tints_masks_and_draws_boxes(predicted) -> None:
    frame, result = predicted
    img = np.asarray(overlay_image(frame, result)).astype(int)
    assert img.shape == frame.color.shape
    union = np.zeros(frame.depth.shape, bool)
    for obj in result.objects:
        m = obj.mask.decode()
        union |= m
        assert np.abs(img[m] - frame.color[m]).sum(1).mean() > 20  # tinted
        x0, _, x1, y1 = (round(v) for v in obj.box_xyxy)
        assert np.abs(img[y1, x0 : x1 + 1] - frame.color[y1, x0 : x1 + 1]).sum() > 0  # box edge
    far = ~union
    far[:40] = False  # labels are drawn above the boxes
    changed = np.abs(img - frame.color).sum(2) > 0
    assert changed[far].mean() < 0.02  # the rest of the image is untouched


def test_scene_traces_hold_the_cloud_meshes_and_grippers(predicted) -> None:
    frame, result = predicted
    traces = scene_traces(frame, result, max_points=5000)
    cloud = traces[0]
    assert cloud["type"] == "scatter3d" and 100 < len(cloud["x"]) <= 5000
    meshes = [t for t in traces if t["type"] == "mesh3d" and "grasp" not in t["name"]]
    assert len(meshes) == len(result.objects)
    for obj, mesh in zip(result.objects, meshes, strict=True):
        centre = np.mean([mesh["x"], mesh["y"], mesh["z"]], axis=1)
        assert np.linalg.norm(centre - obj.pose.position) < 0.1
    grippers = [t for t in traces if "grasp" in t["name"]]
    want = sum(min(3, len(o.grasps)) for o in result.objects)
    assert len(grippers) == want > 0
    best = next(o for o in result.objects if o.grasps).grasps[0]
    g = grippers[0]
    pts = np.stack([g["x"], g["y"], g["z"]], 1)
    assert len(pts) == 24  # palm and two fingers, 8 corners each
    tcp = np.asarray(best.pose.position)
    assert np.linalg.norm(pts - tcp, axis=1).min() < 0.06  # drawn at the grasp


def test_view_command_writes_a_self_contained_page(predicted, tmp_path) -> None:
    frame, result = predicted
    frame.save(tmp_path / "frame")
    (tmp_path / "result.json").write_text(result.model_dump_json())
    out = tmp_path / "view.html"
    assert main(["view", str(tmp_path / "result.json"), "--frame", str(tmp_path / "frame"),
                 "--out", str(out)]) == 0  # fmt: skip
    page = out.read_text()
    assert "<script src=" not in page  # plotly is inlined, nothing to fetch
    assert len(page) > 3_000_000
    assert "Plotly.newPlot" in page and "mesh3d" in page
    assert all(f">{o.label}<" in page for o in result.objects)


def test_view_command_rejects_a_failed_replay_line(tmp_path, capsys) -> None:
    line = {"frame_id": "x", "status": "error", "error": "depth: truncated", "result": None}
    (tmp_path / "line.json").write_text(json.dumps(line))
    assert main(["view", str(tmp_path / "line.json"), "--frame", str(tmp_path)]) == 2
    assert "depth: truncated" in capsys.readouterr().err


def _chromium(url: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    assert CHROMIUM is not None
    return subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--window-size=1450,800", "--virtual-time-budget=20000",
         f"--user-data-dir={out.parent / 'chromium-profile'}", *extra, url],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


@needs_chromium
def test_headless_chromium_draws_the_image_and_the_3d_canvas(predicted, tmp_path) -> None:
    frame, result = predicted
    page = write_view(frame, result, tmp_path / "view.html")
    dom = _chromium(page.as_uri(), tmp_path / "x", "--dump-dom")
    assert 'data-rendered="yes"' in dom.stdout, dom.stderr[-2000:]  # plotly finished drawing
    assert re.search(r'<div id="scene"[^>]*>.*<canvas', dom.stdout, re.S), "no 3-D canvas"
    shot = tmp_path / "shot.png"
    _chromium(page.as_uri(), shot, f"--screenshot={shot}")
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    # Left: the 640x480 image as drawn (its top-left at about (17, 104)).
    drawn = img[110:580, 20:650]
    assert drawn.std() > 20  # a photo-like image, not a blank box
    # Right: the 3-D canvas; the scene's cloud, meshes and grippers make it far from blank.
    canvas = img[150:650, 700:1380]
    non_white = (canvas < 235).any(2).mean()
    assert non_white > 0.05, non_white
    colours = np.unique(canvas.reshape(-1, 3) // 32, axis=0)
    assert len(colours) > 20  # shaded meshes and coloured points, not one flat fill


def test_service_viewer_page_and_result(predicted) -> None:
    frame, _ = predicted
    key = "viewer-test-key"
    with live_server({"WARPGRASP_API_KEY": key}) as url:
        page = httpx.get(f"{url}/viewer")  # the upload page needs no key
        assert page.status_code == 200 and '<form id="frame">' in page.text
        js = httpx.get(f"{url}/viewer/plotly.min.js")
        assert js.status_code == 200 and len(js.content) > 1_000_000
        files = {
            "color": ("color.png", encode_png(frame.color), "image/png"),
            "depth": ("depth.png", encode_png(frame.depth), "image/png"),
            "camera": ("camera.json", json.dumps(frame.camera.to_json()), "application/json"),
        }
        assert httpx.post(f"{url}/viewer", files=files, timeout=120).status_code == 401
        headers = {"Authorization": f"Bearer {key}"}
        r = httpx.post(
            f"{url}/viewer",
            files=files,
            data={"options": json.dumps({"classes": ["mug", "box"]})},
            headers=headers,
            timeout=120,
        )
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert re.findall(r'<script src="([^"]*)"', r.text) == ["/viewer/plotly.min.js"]
        assert r.text.count('"type": "mesh3d"') >= 2 and "data:image/png;base64," in r.text
        bad = httpx.post(
            f"{url}/viewer", files={**files, "depth": ("d.png", b"nope", "image/png")},
            headers=headers, timeout=60,
        )  # fmt: skip
        assert bad.status_code == 422 and "depth" in bad.json()["detail"]
