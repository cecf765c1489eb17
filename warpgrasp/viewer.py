"""A self-contained HTML view of one prediction: the color image with masks, boxes, labels and
scores, and an interactive 3-D scene (observed cloud, fitted meshes, grippers at their grasp
poses). plotly draws the 3-D part; its JavaScript is inlined or written next to the page, never
fetched from a CDN, so a view opens on a robot's offline laptop.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from .frames import RGBDFrame
from .models.grasping.gripper import ROBOTIQ_2F85, Gripper, box_corners
from .pipelines.clouds import backproject
from .results import ObjectResult, PlaceResult, PredictResult

PALETTE = [
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 212),
    (0, 128, 128),
]
PLOTLY_JS_NAME = "plotly.min.js"
PLACED_COLOUR = "rgb(40,170,60)"  # the child where it goes, and the gripper there
# Triangles of a box from box_corners' order (x, y, z bits of the corner index).
_BOX_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
     [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)  # fmt: skip


def _colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


def overlay_image(frame: RGBDFrame, result: PredictResult, alpha: float = 0.45) -> Image.Image:
    """The color image with each object's mask tinted (when the result has masks), its box and
    ``label score`` drawn."""
    img = frame.color.astype(np.float32)
    for i, obj in enumerate(result.objects):
        if obj.mask is not None:
            m = obj.mask.decode()
            if m.shape == img.shape[:2]:
                img[m] = (1 - alpha) * img[m] + alpha * np.array(_colour(i), np.float32)
    out = Image.fromarray(img.clip(0, 255).astype(np.uint8), "RGB")
    draw = ImageDraw.Draw(out)
    for i, obj in enumerate(result.objects):
        if obj.box_xyxy is None:
            continue
        x0, y0, x1, y1 = obj.box_xyxy
        draw.rectangle([x0, y0, x1, y1], outline=_colour(i), width=2)
        text = f"{obj.id} {obj.label} {obj.score:.2f}"
        tx, ty = x0, max(0.0, y0 - 12)
        draw.rectangle(draw.textbbox((tx, ty), text), fill=(0, 0, 0))
        draw.text((tx, ty), text, fill=_colour(i))
    return out


def _png_data_uri(img: Image.Image) -> str:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def scene_traces(
    frame: RGBDFrame,
    result: PredictResult,
    gripper: Gripper = ROBOTIQ_2F85,
    max_points: int = 30000,
    grasps_per_object: int = 3,
    meshes: Sequence[Any] | None = None,
) -> list[dict[str, Any]]:
    """plotly trace dicts, in the camera frame: the observed cloud (colored, subsampled to
    ``max_points``), each object's mesh (from the result, or ``meshes[i]`` as a trimesh when the
    result's meshes were written to files), and its best grasps as gripper boxes."""
    pts, idx = backproject(frame.depth_m, frame.camera)
    centres = [np.asarray(o.pose.position) for o in result.objects]
    if centres:  # the objects and their surroundings, not the far wall
        c = np.asarray(centres)
        near = np.all((pts > c.min(0) - 0.25) & (pts < c.max(0) + 0.25), axis=1)
        pts, idx = pts[near], idx[near]
    rng = np.random.default_rng(0)
    if len(pts) > max_points:
        keep = rng.choice(len(pts), max_points, replace=False)
        pts, idx = pts[keep], idx[keep]
    rgb = frame.color.reshape(-1, 3)[idx]
    traces: list[dict[str, Any]] = [
        {
            "type": "scatter3d",
            "mode": "markers",
            "name": "observed cloud",
            "x": _r(pts[:, 0]),
            "y": _r(pts[:, 1]),
            "z": _r(pts[:, 2]),
            "marker": {"size": 1.5, "color": [f"rgb({r},{g},{b})" for r, g, b in rgb.tolist()]},
            "hoverinfo": "skip",
        }
    ]
    for i, obj in enumerate(result.objects):
        colour = "rgb({},{},{})".format(*_colour(i))
        mesh = meshes[i] if meshes is not None else _result_mesh(obj)
        if mesh is not None and len(mesh.faces):
            traces.append(
                _mesh3d(
                    f"{obj.id} {obj.label}",
                    np.asarray(mesh.vertices),
                    np.asarray(mesh.faces),
                    color=colour,
                    opacity=0.55,
                    showlegend=True,
                    hovertext=f"{obj.id} {obj.label} ({obj.score:.2f})",
                )
            )
        for rank, g in enumerate(obj.grasps[:grasps_per_object]):
            traces.append(_gripper_trace(g.pose.as_array(), g.width_m, gripper, colour, obj, rank))
    return traces


def _result_mesh(obj: ObjectResult) -> Any:
    return obj.mesh.to_trimesh() if obj.mesh is not None else None


def _gripper_trace(
    pose: np.ndarray, width: float, gripper: Gripper, colour: str, obj: ObjectResult, rank: int
) -> dict[str, Any]:
    """The gripper's palm and fingers at ``pose`` as one mesh3d (three boxes)."""
    verts, faces = _gripper_boxes(pose, width, gripper)
    return _mesh3d(
        f"{obj.id} grasp {rank + 1}",
        verts,
        faces,
        color=colour,
        opacity=0.9 if rank == 0 else 0.35,
        showlegend=rank == 0,
        flatshading=True,
        hovertext=f"{obj.id} {obj.label} grasp {rank + 1}: width "
        f"{width * 1000:.0f} mm, score {obj.grasps[rank].score:.2f}",
    )


def _gripper_boxes(
    pose: np.ndarray, width: float, gripper: Gripper
) -> tuple[np.ndarray, np.ndarray]:
    """The corners (8B, 3) and triangles (12B, 3) of the gripper's B boxes at ``pose``."""
    boxes = list(gripper.boxes(width).values())
    verts = np.concatenate([box_corners(pose, box) for box in boxes])
    faces = np.concatenate([_BOX_FACES + 8 * n for n in range(len(boxes))])
    return verts, faces


def _mesh3d(name: str, v: np.ndarray, f: np.ndarray, **style: Any) -> dict[str, Any]:
    """A plotly mesh3d trace of vertices (V, 3) and triangles (F, 3)."""
    return {
        "type": "mesh3d",
        "name": name,
        "x": _r(v[:, 0]),
        "y": _r(v[:, 1]),
        "z": _r(v[:, 2]),
        "i": f[:, 0].tolist(),
        "j": f[:, 1].tolist(),
        "k": f[:, 2].tolist(),
        **style,
    }


def _r(a: np.ndarray) -> list[float]:
    return np.round(a.astype(np.float64), 4).tolist()


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>warpgrasp: {title}</title>
{script}
<style>
body {{ font-family: system-ui, sans-serif; margin: 1em; color: #222; }}
.row {{ display: flex; gap: 1em; flex-wrap: wrap; align-items: flex-start; }}
#image img {{ max-width: 640px; width: 100%; border: 1px solid #ccc; }}
#scene {{ width: 720px; height: 560px; border: 1px solid #ccc; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
td, th {{ border-bottom: 1px solid #ddd; padding: 2px 8px; text-align: right; }}
td:nth-child(2), th:nth-child(2) {{ text-align: left; }}
</style></head>
<body>
<h2>{title}</h2>
<p>{summary}</p>
<div class="row">
<div id="image"><img alt="color image with masks, boxes and labels" src="{image}"></div>
<div id="scene"></div>
</div>
<table><tr><th>id</th><th>label</th><th>score</th><th>points</th><th>fit chamfer (mm)</th>
<th>grasps</th><th>best grasp width (mm)</th></tr>
{rows}
</table>
<script>
const traces = {traces};
Plotly.newPlot("scene", traces, {{
  margin: {{l: 0, r: 0, t: 0, b: 0}}, showlegend: true, legend: {{x: 0, y: 1}},
  scene: {{aspectmode: "data",
           camera: {{eye: {{x: 0.2, y: -0.9, z: -1.2}}, up: {{x: 0, y: -1, z: 0}}}},
           xaxis: {{title: "x (m)"}}, yaxis: {{title: "y (m)"}}, zaxis: {{title: "z (m)"}}}}
}}, {{responsive: true}}).then(() => {{ document.body.dataset.rendered = "yes"; }});
</script>
</body></html>
"""


UPLOAD_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>warpgrasp viewer</title>
<style>body { font-family: system-ui, sans-serif; margin: 2em; max-width: 40em; }
label { display: block; margin: .6em 0; } #status { color: #b00; white-space: pre-wrap; }</style>
</head><body>
<h2>warpgrasp: see what the service sees</h2>
<p>Upload one saved frame (ARCHITECTURE.md "Saved frame"): the answer is drawn with masks,
boxes, labels, the fitted meshes and the grippers at their grasp poses.</p>
<form id="frame">
<label>color (PNG or JPEG) <input type="file" name="color" accept="image/*" required></label>
<label>depth (16-bit PNG) <input type="file" name="depth" accept="image/png" required></label>
<label>camera.json <input type="file" name="camera" accept=".json,application/json" required>
</label>
<label>classes (optional, comma-separated) <input type="text" name="classes"></label>
<label>API key (when the server has one) <input type="password" name="key"></label>
<button type="submit">predict</button>
</form>
<p id="status"></p>
<script>
document.getElementById("frame").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const f = ev.target, status = document.getElementById("status");
  const body = new FormData();
  for (const n of ["color", "depth", "camera"]) body.append(n, f[n].files[0]);
  const classes = f.classes.value.split(",").map(s => s.trim()).filter(s => s);
  if (classes.length) body.append("options", JSON.stringify({classes}));
  const headers = f.key.value ? {Authorization: "Bearer " + f.key.value} : {};
  status.textContent = "working...";
  const r = await fetch("viewer", {method: "POST", body, headers});
  const text = await r.text();
  if (!r.ok) {
    let detail = text;
    try { detail = JSON.parse(text).detail; } catch (e) {}
    status.textContent = "error " + r.status + ": " + detail;
    return;
  }
  document.open(); document.write(text); document.close();
});
</script>
</body></html>
"""


def render_html(
    frame: RGBDFrame,
    result: PredictResult,
    plotly_js: str | None = None,
    gripper: Gripper = ROBOTIQ_2F85,
    meshes: Sequence[Any] | None = None,
    title: str | None = None,
    summary: str | None = None,
    extra_traces: Sequence[dict[str, Any]] = (),
) -> str:
    """One page. ``plotly_js``: None inlines plotly (a single ~5 MB file that works anywhere);
    a relative path (e.g. ``../plotly.min.js``) references a copy written with
    ``write_plotly_js`` (a replay's many pages share one). ``title``, ``summary`` and
    ``extra_traces`` (plotly trace dicts, camera frame) replace or add to what the page says
    and draws (the placement view's)."""
    if plotly_js is None:
        from plotly.offline import get_plotlyjs

        script = f'<script type="text/javascript">{get_plotlyjs()}</script>'
    else:
        script = f'<script src="{html.escape(plotly_js)}"></script>'
    rows = "\n".join(
        "<tr><td>{}</td><td>{}</td><td>{:.2f}</td><td>{}</td><td>{:.1f}</td><td>{}</td>"
        "<td>{}</td></tr>".format(
            o.id,
            html.escape(o.label),
            o.score,
            o.num_points,
            o.fit.observed_chamfer_mm,
            len(o.grasps),
            f"{o.grasps[0].width_m * 1000:.0f}" if o.grasps else "-",
        )
        for o in result.objects
    )
    total = result.timings_ms.get("total_ms")
    if summary is None:
        summary = f"{len(result.objects)} objects" + (
            f", {total / 1000:.2f} s" if total is not None else ""
        )
    traces = scene_traces(frame, result, gripper, meshes=meshes) + list(extra_traces)
    return _PAGE.format(
        title=html.escape(title or f"frame {result.frame_id}"),
        script=script,
        summary=html.escape(summary),
        image=_png_data_uri(overlay_image(frame, result)),
        rows=rows,
        traces=json.dumps(traces),
    )


def render_place_html(
    frame: RGBDFrame,
    result: PlaceResult,
    plotly_js: str | None = None,
    gripper: Gripper = ROBOTIQ_2F85,
) -> str:
    """The placement as one page: the frame's image with the child's and the parent's masks,
    and in 3D the observed cloud, both fitted meshes where they are, the child's mesh where it
    goes (green), and the gripper at its pick grasp, at the place pose (green) and at the
    pre-place pose (faint)."""
    child = result.child.model_copy(update={"grasps": [result.grasp] if result.grasp else []})
    shown = PredictResult(
        frame_id=result.frame_id, timings_ms=result.timings_ms, objects=[child, result.parent]
    )
    extra: list[dict[str, Any]] = []
    mesh = _result_mesh(result.child)
    if mesh is not None and len(mesh.faces):
        motion = result.motion.as_array()
        v = np.asarray(mesh.vertices) @ motion[:3, :3].T + motion[:3, 3]
        extra.append(
            _mesh3d(
                f"{result.child.id} {result.child.label} at the placement",
                v,
                np.asarray(mesh.faces),
                color=PLACED_COLOUR,
                opacity=0.8,
                showlegend=True,
            )
        )
    if result.grasp is not None and result.place_pose is not None:
        for name, pose, opacity in (
            ("gripper at the placement", result.place_pose, 0.9),
            ("gripper before it (pre-place)", result.pre_place_pose, 0.3),
        ):
            if pose is None:
                continue
            extra.append(
                _gripper_mesh(pose.as_array(), result.grasp.width_m, gripper, name, opacity)
            )
    grasp = (
        f"grasp from {result.grasp.source}"
        if result.grasp
        else f"no grasp: {result.no_grasp_reason}"
    )
    summary = (
        f"{result.child.label} {result.child.id} on {result.parent.label} {result.parent.id} by "
        f"{result.demonstration}: score {result.score:.2f}, residual "
        f"{result.residual_m * 1000:.1f} mm, refined {result.refined_m * 1000:.1f} mm, {grasp}"
    )
    return render_html(
        frame, shown, plotly_js, gripper, title=f"placement in frame {result.frame_id}",
        summary=summary, extra_traces=extra,
    )  # fmt: skip


def _gripper_mesh(
    pose: np.ndarray, width: float, gripper: Gripper, name: str, opacity: float
) -> dict[str, Any]:
    """The gripper's palm and fingers at ``pose`` as one mesh3d, in the placement's colour."""
    verts, faces = _gripper_boxes(pose, width, gripper)
    return _mesh3d(
        name, verts, faces, color=PLACED_COLOUR,
        opacity=opacity, showlegend=True, flatshading=True,
    )  # fmt: skip


def write_plotly_js(folder: str | Path) -> Path:
    from plotly.offline import get_plotlyjs

    path = Path(folder) / PLOTLY_JS_NAME
    if not path.is_file():
        _atomic_write(path, get_plotlyjs())
    return path


def write_view(
    frame: RGBDFrame,
    result: PredictResult,
    out: str | Path,
    plotly_js: str | None = None,
    meshes: Sequence[Any] | None = None,
) -> Path:
    out = Path(out)
    _atomic_write(out, render_html(frame, result, plotly_js, meshes=meshes))
    return out


def write_thumbnail(frame: RGBDFrame, result: PredictResult, out: str | Path) -> Path:
    img = overlay_image(frame, result)
    img.thumbnail((240, 180))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    img.save(tmp, format="JPEG", quality=85)
    tmp.replace(out)
    return out


def write_index(out_dir: str | Path, entries: Sequence[dict[str, Any]]) -> Path:
    """``index.html`` of a replay: one tile per frame (thumbnail, link to its view, status)."""
    tiles = []
    for e in entries:
        name = html.escape(str(e["frame_id"]))
        if e.get("status") == "ok":
            tiles.append(
                f'<a class="tile" href="{html.escape(e["view"])}"><img src="'
                f'{html.escape(e["thumbnail"])}" alt="{name}"><br>{name}: '
                f"{e['objects']} objects</a>"
            )
        else:
            tiles.append(
                f'<div class="tile error">{name}<br>error: {html.escape(str(e.get("error")))}</div>'
            )
    page = (
        '<!doctype html><html lang="en"><head><meta charset="utf-8"><title>warpgrasp replay'
        "</title><style>body{font-family:system-ui,sans-serif;margin:1em}"
        ".tile{display:inline-block;width:250px;margin:4px;vertical-align:top;font-size:.85em}"
        ".error{color:#b00;border:1px solid #b00;padding:4px}</style></head><body>"
        f"<h2>warpgrasp replay: {len(entries)} frames</h2>" + "\n".join(tiles) + "</body></html>"
    )
    path = Path(out_dir) / "index.html"
    _atomic_write(path, page)
    return path


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
