"""Shape-fit benchmark: our warp inference against a faithful re-implementation of the paper's,
in the same process on the same inputs.

Inputs: partial views (2,000 points, 1 mm noise, random poses, a camera 20–70° above the table)
of held-out mugs — procedural ones from seeds never used for learning, and the 20 real mug meshes
of ../shared/data/meshes/mugs_train when present. Metric: symmetric Chamfer (mm) between the
completed shape and the full surface, and seconds per object. Models: our bundled mug and the
paper's learned mug model (../shared/data/paper_models/mugs.npz, when present).

    python bench/shape_fit.py [--objects 3] [--modes so3,upright,hemisphere] [--no-paper]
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
from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import FitConfig, ShapeFitter
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.shape.model import load_shape_model
from warpgrasp.models.shape.rotations import axis_angle, random_rotations
from warpgrasp.models.zoo import load_model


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


def make_view(mesh: trimesh.Trimesh, mode: str, rng: np.random.Generator):
    """(partial cloud, full surface, up) for one random pose of mesh."""
    mesh = mesh.copy()
    rot = (
        random_rotations(1, rng)[0]
        if mode == "so3"
        else axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))
    )
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = rng.normal(scale=0.05, size=3)
    mesh.apply_transform(pose)
    el, az = rng.uniform(np.radians(20), np.radians(70)), rng.uniform(0, 2 * np.pi)
    view = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cloud = procedural.partial_view(mesh, 2000, rng, view_dir=view, noise_m=0.001)
    return cloud, sample_surface(mesh, 10000, seed=0), np.array([0.0, 0.0, 1.0])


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
    args = ap.parse_args()
    torch.set_num_threads(min(2, torch.get_num_threads()))
    models = {"ours (bundled mug)": load_model("mug")}
    paper_path = SHARED_DATA / "paper_models" / "mugs.npz"
    if paper_path.exists():
        models["paper's mug model"] = load_shape_model(paper_path)
    modes = args.modes.split(",")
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
    if not args.no_write:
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


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"done in {time.perf_counter() - t0:.0f} s")
