"""Shape-fit benchmark: our warp inference against a faithful re-implementation of the paper's,
in the same process on the same inputs.

Inputs: partial views (2,000 points, 1 mm noise, random poses, a camera 20–70° above the table)
of held-out mugs — procedural ones from seeds never used for learning, and the 20 real mug meshes
of ../shared/data/meshes/mugs_train when present. Metric: symmetric Chamfer (mm) between the
completed shape and the full surface, and seconds per object. Models: our bundled mug and the
paper's learned mug model (../shared/data/paper_models/mugs.npz, when present).

    python bench/shape_fit.py [--objects 3] [--modes so3,upright,hemisphere] [--no-paper]

A second section, the issue's real-mug target (at most 4.5 mm median Chamfer in full SO(3)):
all 20 real mugs, each seen once through a rendered 640x480 depth camera (a wall behind it, as
a real camera sees a table or a room), fitted as the pipeline fits: with and without the
frame's free space, our bundled model and the paper's model under our inference, and the
paper's whole method (its model and its inference) on the first ``--paper-real`` of them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.paper_method import paper_fit
from bench.report import SHARED_DATA, chamfer_mm, machine, table, write_section
from warpgrasp.frames import RGBDFrame
from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.free_space import FreeSpace
from warpgrasp.models.shape.inference import FitConfig, ShapeFitter
from warpgrasp.models.shape.learning import load_meshes, sample_surface
from warpgrasp.models.shape.model import load_shape_model
from warpgrasp.models.shape.rotations import axis_angle, random_rotations
from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines.clouds import backproject, free_space
from warpgrasp.synthetic import D435_640, look_at

REAL_MUGS = SHARED_DATA / "meshes" / "mugs_train"
WALL_M = 1.2  # what the camera sees behind the mug: free space needs a measured background


def held_out_mugs(count: int) -> list[tuple[str, trimesh.Trimesh]]:
    """Alternate procedural held-out mugs and real ones (when the shared data is present)."""
    real = sorted((SHARED_DATA / "meshes" / "mugs_train").glob("*.stl"), key=lambda p: int(p.stem))
    out = []
    for i in range(count):
        if real and i % 2 == 1:
            mesh = trimesh.load(real[(i // 2) % len(real)], force="mesh")
            mesh.apply_translation(-mesh.bounds.mean(0))
            out.append((f"real-{real[(i // 2) % len(real)].stem}", mesh))
        else:
            seed = procedural.HELD_OUT_SEED_START + i
            out.append((f"procedural-{seed}", procedural.generate("mug", seed)))
    return out


def random_attitude(mode: str, rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation of a test pose: any rotation for so3, else a yaw about z."""
    if mode == "so3":
        return random_rotations(1, rng)[0]
    return axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))


def towards_camera(rng: np.random.Generator) -> np.ndarray:
    """Unit vector from the object to a camera 20-70 deg above the table, any azimuth."""
    el, az = rng.uniform(np.radians(20), np.radians(70)), rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def make_view(mesh: trimesh.Trimesh, mode: str, rng: np.random.Generator):
    """(partial cloud, full surface, up) for one random pose of mesh."""
    mesh = mesh.copy()
    pose = np.eye(4)
    pose[:3, :3] = random_attitude(mode, rng)
    pose[:3, 3] = rng.normal(scale=0.05, size=3)
    mesh.apply_transform(pose)
    view = -towards_camera(rng)
    cloud = procedural.partial_view(mesh, 2000, rng, view_dir=view, noise_m=0.001)
    return cloud, sample_surface(mesh, 10000, seed=0), np.array([0.0, 0.0, 1.0])


def render_view(
    mesh: trimesh.Trimesh, mode: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, FreeSpace]:
    """(2,000-point cloud, full surface, up, free space), all in the camera's frame, of mesh in
    a random pose (so3: any rotation; else a yaw) seen 0.6 m away from 20-70 deg above, through
    a raycast 640x480 depth image with 1 mm noise and a wall behind the mug."""
    import open3d as o3d

    mesh = mesh.copy()
    pose = np.eye(4)
    pose[:3, :3] = random_attitude(mode, rng)
    mesh.apply_transform(pose)
    eye = 0.6 * towards_camera(rng)
    world_to_cam = np.linalg.inv(look_at(eye, np.zeros(3)))
    mesh.apply_transform(world_to_cam)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    cam = D435_640
    # one ray per pixel, through the point the pipeline back-projects it from (clouds.backproject)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).astype(np.float32)  # (H, W, 6)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # = depth: the rays' z is 1
    hit = np.isfinite(t)
    z = np.where(hit, t, WALL_M) + rng.normal(scale=0.001, size=t.shape)
    frame = RGBDFrame(
        np.zeros((cam.height, cam.width, 3), np.uint8), np.round(z * 1000).astype(np.uint16), cam
    )
    pts, _ = backproject(frame.depth_m, cam, hit)
    cloud = pts[rng.choice(len(pts), min(2000, len(pts)), replace=False)]
    up = world_to_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return cloud, sample_surface(mesh, 10000, seed=0), up, free_space(frame, hit, pts)


def _real_row(
    mode: str, method: str, free: bool, chamfers: list, seconds: str, first: list
) -> list:
    """One row of the real-mug table: Chamfer figures (mm) of every mug, and of the first few."""
    return [
        mode,
        method,
        "yes" if free else "no",
        len(chamfers),
        f"{np.median(chamfers):.2f}",
        f"{np.mean(chamfers):.2f}",
        f"{sum(x <= 4.5 for x in chamfers)}/{len(chamfers)}",
        seconds,
        f"{np.median(first):.2f}" if first else "–",
    ]


def real_mug_section(models: dict, paper_count: int, seed: int = 2023) -> str | None:
    """Every real mug through a rendered depth camera (see the module), so3 and upright."""
    if not REAL_MUGS.is_dir():
        print("real mugs: skipped (no ../shared/data/meshes/mugs_train)")
        return None
    loaded, paths = load_meshes(REAL_MUGS)  # centred on their bounding boxes
    order = np.argsort([int(p.stem) for p in paths])  # 0, 1, 2, ... (not 0, 1, 10, ...)
    meshes = [loaded[i] for i in order]
    rows = []
    for mode in ("so3", "upright"):
        rng = np.random.default_rng(seed)
        views = [render_view(mesh, mode, rng) for mesh in meshes]
        for model_name, model in models.items():
            fitter = ShapeFitter(model, FitConfig(mode=mode))  # type: ignore[arg-type]
            fitter.fit(views[0][0], up=views[0][2])  # warm-up, not timed
            for with_free in (True, False):
                fits = [
                    fitter.fit(cloud, up=up, free_space=fs if with_free else None)
                    for cloud, _, up, fs in views
                ]
                c = [chamfer_mm(f.completed, v[1]) for f, v in zip(fits, views, strict=True)]
                first = c[:paper_count]
                print(
                    f"real mugs {mode:<8} {model_name:<20} free space {with_free!s:<5} "
                    f"median {np.median(c):.2f} mm: {np.round(c, 1).tolist()}",
                    flush=True,
                )
                name = "our bundled mug" if model_name.startswith("ours") else "the paper's model"
                seconds = f"{np.median([f.seconds for f in fits]):.2f}"
                rows.append(_real_row(mode, f"our inference, {name}", with_free, c, seconds, first))
        paper_model = models.get("paper's mug model")
        if paper_count and paper_model is not None:
            runs = [
                paper_fit(paper_model, cloud, mode=mode, up=up)
                for cloud, _, up, _ in views[:paper_count]
            ]
            c = [chamfer_mm(r["completed"], v[1]) for r, v in zip(runs, views, strict=False)]
            print(f"real mugs {mode:<8} paper's method: {np.round(c, 1).tolist()}", flush=True)
            seconds = f"{np.median([r['seconds'] for r in runs]):.1f}"
            rows.append(
                _real_row(mode, "paper's method (its model, its inference)", False, c, seconds, c)
            )
    header = [
        "mode",
        "method",
        "free space",
        "mugs",
        "Chamfer mm (median)",
        "mean",
        "at most 4.5 mm",
        "s/object",
        f"median on the first {paper_count}",
    ]
    return table(header, rows)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--objects", type=int, default=3, help="objects per mode")
    ap.add_argument("--modes", default="so3,upright,hemisphere")
    ap.add_argument("--no-paper", action="store_true", help="skip the (slow) paper method")
    ap.add_argument(
        "--paper-on-every-model",
        action="store_true",
        help="also run the paper's method with the paper's model (~50 s a fit; by default it "
        "runs on our bundled model only, which compares the two inferences on one model)",
    )
    ap.add_argument("--no-write", action="store_true", help="print only, leave docs/BENCHMARKS.md")
    ap.add_argument(
        "--paper-real",
        type=int,
        default=3,
        help="real mugs the paper's whole method also fits, per mode (about 50 s each)",
    )
    ap.add_argument("--no-real", action="store_true", help="skip the real-mug section")
    ap.add_argument("--real-only", action="store_true", help="only the real-mug section")
    args = ap.parse_args()
    torch.set_num_threads(min(2, torch.get_num_threads()))
    models = {"ours (bundled mug)": load_model("mug")}
    paper_path = SHARED_DATA / "paper_models" / "mugs.npz"
    if paper_path.exists():
        models["paper's mug model"] = load_shape_model(paper_path)
    modes = [] if args.real_only else args.modes.split(",")
    rows, raw = [], {}
    objects = held_out_mugs(args.objects)
    for mode in modes:
        rng = np.random.default_rng(2023)
        views = [(name, *make_view(mesh, mode, rng)) for name, mesh in objects]
        for model_name, model in models.items():
            fitter = ShapeFitter(model, FitConfig(mode=mode))  # type: ignore[arg-type]
            fitter.fit(views[0][1], up=views[0][3])  # warm-up (first-call allocations), not timed
            ours_c, ours_t, paper_c, paper_t, partial_c = [], [], [], [], []
            for name, cloud, full, up in views:
                fit = fitter.fit(cloud, up=up)
                ours_c.append(chamfer_mm(fit.completed, full))
                ours_t.append(fit.seconds)
                partial_c.append(chamfer_mm(cloud, full))
                run_paper = not args.no_paper and (
                    args.paper_on_every_model or model_name.startswith("ours")
                )
                if run_paper:
                    p = paper_fit(model, cloud, mode=mode, up=up)
                    paper_c.append(chamfer_mm(p["completed"], full))
                    paper_t.append(p["seconds"])
                print(
                    f"{mode:<10} {model_name:<20} {name:<16} ours {ours_c[-1]:5.2f} mm {ours_t[-1]:5.2f} s"
                    + (f" | paper {paper_c[-1]:5.2f} mm {paper_t[-1]:5.1f} s" if paper_c else "")
                    + f" | partial alone {partial_c[-1]:5.2f} mm",
                    flush=True,
                )
            med = lambda v: f"{np.median(v):.2f}" if v else "–"  # noqa: E731
            speedup = f"{np.median(paper_t) / np.median(ours_t):.0f}x" if paper_t else "–"
            rows.append(
                [
                    mode,
                    model_name,
                    len(views),
                    med(ours_c),
                    med(ours_t),
                    med(paper_c),
                    med(paper_t),
                    speedup,
                    med(partial_c),
                ]
            )
            raw[(mode, model_name)] = (ours_c, paper_c)
    header = [
        "mode",
        "model",
        "objects",
        "ours: Chamfer mm (median)",
        "ours: s/object",
        "paper: Chamfer mm",
        "paper: s/object",
        "speed-up",
        "partial view alone: Chamfer mm",
    ]
    text = table(header, rows)
    print(text)
    if modes and not args.no_write:
        write_section(
            "shape_fit",
            f"""## Shape fit: warp inference vs the paper's method (`bench/shape_fit.py`)

Machine: {machine()}.
Held-out mugs ({args.objects} per mode: procedural seeds from {procedural.HELD_OUT_SEED_START} and, alternating, real
meshes from `../shared/data/meshes/mugs_train`), one random pose each (so3: any rotation; upright and
hemisphere: yaw about z with the table's up known), 2,000-point partial views with 1 mm noise, seed 2023.
Chamfer: symmetric mean nearest-neighbour distance between the completed shape and 10,000 samples of
the full surface. Paper method: `bench/paper_method.py` (12 starts x 100 Adam steps, lr 1e-2, beta 1e-2,
1,000-point subsample; its upright mode is yaw only). Both run in this process on the same clouds.

{text}
""",
        )
    if args.no_real:
        return
    real = real_mug_section(models, 0 if args.no_paper else args.paper_real)
    if real is None:
        return
    print(real)
    if not args.no_write:
        write_section(
            "shape_fit_real",
            f"""## Shape completion of REAL mugs through a depth camera (`bench/shape_fit.py`)

Machine: {machine()}.
All 20 real mug meshes of `../shared/data/meshes/mugs_train` (none of them used to learn our
bundled mug, which is learned from procedural mugs only; the paper's mug model is learned from
ShapeNet mugs), each in one random pose (so3: any rotation; upright: a yaw) seen 0.6 m away from
20-70 deg above through a raycast 640x480 depth image (1 mm noise, a wall 1.2 m behind), 2,000
points of what it sees; seed 2023. "Free space": the frame's free space goes into the fit, as
`POST /predict` does (a completed shape may not cover pixels where the camera saw the wall).
Chamfer as above. Target (issue #18): at most 4.5 mm median in so3, under 1 s per object. The
paper's whole method (its model and its 12 x 100-step inference) fits the first
{args.paper_real} mugs of each mode; the last column gives every row's median on those.

{real}
""",
        )


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"done in {time.perf_counter() - t0:.0f} s")
