"""Placement success in pybullet (METHOD.md §3b's protocol), SYNTHETIC: held-out procedural
instances of every category, observed as clean full clouds (2,000 surface points, 1 mm noise);
the fits, the transfer of the one bundled demonstration per task and the refinement are the
project's own code, the physics is pybullet's.

Per trial: the parent stands upright at a random yaw; the child stands upright at a random yaw
elsewhere, or is held tilted (roll and pitch within +-60 degrees); both are fitted (the parent
upright, the child over all rotations when tilted); the child mesh is teleported by the
predicted motion and let go. Success: touching the parent and not the table after 2 s (since
2026-12-21 late: a mug fallen against the tree counted before), a bottle within 15 degrees of
upright, and apart when flipped (no interpenetration). "clear at release" also needs the
real meshes to overlap by at most 5 mm where the child is let go (a robot cannot push one
object 2 cm into another; Bullet's depenetration forgives it).

The same tasks from rendered RGB-D frames through the whole pipeline (run_task_rendered), and,
where ../shared/data is present, the tasks with a mug again with the REAL mug meshes of
meshes/mugs_train as the mug (still our simulation, and our renderer for the frames).

    python bench/placement.py [--trials 100] [--rendered-trials 30] [--no-real-mugs]
                              [--tasks mug_on_tree,bowl_on_mug,bottle_in_box] [--no-write]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import SHARED_DATA, machine, table, wilson, write_section
from warpgrasp.models.placing.contact import Contact, Surface
from warpgrasp.models.placing.predict import predict_placement
from warpgrasp.models.shape.inference import fit_shape
from warpgrasp.models.shape.procedural import HELD_OUT_SEED_START, generate
from warpgrasp.models.shape.rotations import axis_angle
from warpgrasp.models.zoo import load_model
from warpgrasp.models.zoo.place_demos import TASKS, load_bundled_placements
from warpgrasp.placement_simulation import PlacementSimulator, PlaceTrialConfig

INSTANCES = 20  # held-out meshes per category, cycled over the trials (V-HACD is cached per mesh)
UP = np.array([0.0, 0.0, 1.0])
CLEAR_M = 0.005
REAL_MUGS = SHARED_DATA / "meshes" / "mugs_train"
MUG_TASKS = ("mug_on_tree", "bowl_on_mug")  # the tasks a real mug mesh can stand in for
RENDERED_COLUMNS = ["task", "meshes", "frames", "placed", "placed, clear", "failures", "s"]


def real_mug_paths() -> list[Path]:
    """The REAL mug meshes of ../shared/data/meshes/mugs_train (none without the shared data)."""
    return sorted(REAL_MUGS.glob("*.stl"), key=lambda p: int(p.stem))


def instance(category: str, k: int, real_mugs: bool = False) -> trimesh.Trimesh:
    """Held-out instance ``k`` of a category: procedural, or with ``real_mugs`` one of the real
    mug meshes for a mug (centred and at half height, as the procedural ones are)."""
    if real_mugs and category == "mug":
        paths = real_mug_paths()
        mesh = trimesh.load(paths[k % len(paths)], force="mesh")
        mesh.apply_translation(-mesh.bounds.mean(0))
        return mesh
    return generate(category, HELD_OUT_SEED_START + k)


def _pose(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def _cloud(mesh: trimesh.Trimesh, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    pts = np.asarray(trimesh.sample.sample_surface(mesh, 2000, seed=int(rng.integers(2**31)))[0])
    return pts @ pose[:3, :3].T + pose[:3, 3] + rng.normal(scale=0.001, size=pts.shape)


def _overlap_m(
    child: trimesh.Trimesh, child_pose: np.ndarray, parent: trimesh.Trimesh, parent_pose: np.ndarray
) -> float:
    """Deepest overlap of the real meshes at release (the same test the refinement uses)."""
    c = Surface.from_mesh(
        child.vertices @ child_pose[:3, :3].T + child_pose[:3, 3], child.faces, 20000
    )
    p = Surface.from_mesh(
        parent.vertices @ parent_pose[:3, :3].T + parent_pose[:3, 3], parent.faces, 20000
    )
    return Contact(c, p).penetration_m()


def run_task(task: str, trials: int, seed: int, real_mugs: bool = False) -> dict[str, list]:
    child_cat, parent_cat = TASKS[task]
    demo = next(d for d in load_bundled_placements() if d.name == task)
    child_model, parent_model = load_model(child_cat), load_model(parent_cat)
    cfg = PlaceTrialConfig(max_tilt_deg=15.0 if child_cat == "bottle" else None)
    sims: dict[tuple[int, int], PlacementSimulator] = {}
    out: dict[str, list] = defaultdict(list)
    for setting in ("upright", "tilted"):
        for i in range(trials):
            rng = np.random.default_rng([seed, sum(map(ord, task)), setting == "tilted", i])
            ci, pi = i % INSTANCES, (i * 7 + 3) % INSTANCES
            child = instance(child_cat, ci, real_mugs)
            parent = instance(parent_cat, pi, real_mugs)
            if (ci, pi) not in sims:
                sims[ci, pi] = PlacementSimulator(child, parent, cfg)
            parent_pose = _pose(
                axis_angle(UP, rng.uniform(0, 2 * np.pi)), [0.0, 0.0, -parent.bounds[0, 2]]
            )
            rot = axis_angle(UP, rng.uniform(0, 2 * np.pi))
            if setting == "tilted":
                rot = (
                    axis_angle([1, 0, 0], np.deg2rad(rng.uniform(-60, 60)))
                    @ axis_angle([0, 1, 0], np.deg2rad(rng.uniform(-60, 60)))
                    @ rot
                )
            child_pose = _pose(rot, [0.35, rng.uniform(-0.1, 0.1), 0.15])
            t0 = time.perf_counter()
            parent_cloud, child_cloud = (
                _cloud(parent, parent_pose, rng),
                _cloud(child, child_pose, rng),
            )
            parent_fit = fit_shape(parent_model, parent_cloud, up=UP, mode="upright")
            child_fit = fit_shape(
                child_model, child_cloud, up=UP, mode="upright" if setting == "upright" else "so3"
            )
            fit_s = time.perf_counter() - t0
            for refine in (False, True):
                placement = predict_placement(
                    demo,
                    child_fit,
                    parent_fit,
                    refine=refine,
                    child_observed=child_cloud,
                    parent_observed=parent_cloud,
                )
                target = placement.motion @ child_pose
                result = sims[ci, pi].trial(parent_pose, target)
                overlap = _overlap_m(child, target, parent, parent_pose)
                key = f"{setting}/{'refined' if refine else 'transfer'}"
                out[key].append(
                    (result.success, result.success and overlap <= CLEAR_M, result.reason)
                )
                out[f"{key}/ms"].append((placement.seconds + placement.refine_seconds) * 1000)
                out[f"{key}/moved_mm"].append(placement.refined_m * 1000)
            out[f"{setting}/fit_s"].append(fit_s)
            print(
                f"{task} {setting} {i}: transfer {out[f'{setting}/transfer'][-1]}, refined {out[key][-1]}"
                f" moved {out[f'{key}/moved_mm'][-1]:.1f} mm, fit {fit_s:.1f} s",
                flush=True,
            )
    return out


def rendered_frame(task: str, i: int, seed: int, real_mugs: bool = False) -> tuple:
    """Trial ``i``'s rendered frame of a task (SYNTHETIC): its meshes by category, the parent
    and the child as placed (synthetic.SceneObject), the camera's pose and the scene: both
    objects upright at random yaws on a table, apart, a D435 at 640x480 (ray-cast, the sensor
    model on top) looking down at 50 degrees from 0.9 m."""
    from warpgrasp import synthetic

    child_cat, parent_cat = TASKS[task]
    rng = np.random.default_rng([seed, sum(map(ord, task)), 2, i])
    ci, pi = i % INSTANCES, (i * 7 + 3) % INSTANCES
    meshes = {
        child_cat: instance(child_cat, ci, real_mugs),
        parent_cat: instance(parent_cat, pi, real_mugs),
    }
    make = lambda c, _s, m=meshes: m[c].copy()  # noqa: E731
    try:
        parent_obj, child_obj = synthetic.place_objects(
            [parent_cat, child_cat], rng, area=0.35, make=make
        )
    except RuntimeError:  # two large objects (a real mug and a wide bowl): a wider table
        parent_obj, child_obj = synthetic.place_objects(
            [parent_cat, child_cat], rng, area=0.6, make=make
        )
    centre = (parent_obj.pose[:2, 3] + child_obj.pose[:2, 3]) / 2
    camera = synthetic.orbit_camera(centre, 0.9, 50.0, rng.uniform(0, 2 * np.pi))
    scene = synthetic.render(
        [parent_obj, child_obj], synthetic.D435_640, camera, rng, method="raycast"
    )
    return meshes, parent_obj, child_obj, camera, scene


def run_task_rendered(
    task: str, trials: int, seed: int, real_mugs: bool = False
) -> dict[str, list]:
    """The same task from rendered RGB-D frames through the whole pipeline (Pipeline.place:
    the clutter segmenter, naming of the two categories, the fits, the transfer, the
    refinement): both objects stand upright at random yaws on a table, apart, seen from a
    D435 at 640x480 (ray-cast, the sensor model on top); the child is teleported by the motion
    the pipeline answers, in the world frame. A frame where the pipeline finds no child or
    parent fails as "not found"."""
    from warpgrasp.pipelines.factory import build_pipeline, bundled_models
    from warpgrasp.pipelines.placement import PlacementError
    from warpgrasp.results import PlaceRequest
    from warpgrasp.settings import Settings

    child_cat, parent_cat = TASKS[task]
    pipeline = build_pipeline(Settings(), bundled_models())
    cfg = PlaceTrialConfig(max_tilt_deg=15.0 if child_cat == "bottle" else None)
    sims: dict[tuple[int, int], PlacementSimulator] = {}
    out: dict[str, list] = defaultdict(list)
    for i in range(trials):
        ci, pi = i % INSTANCES, (i * 7 + 3) % INSTANCES
        meshes, parent_obj, child_obj, camera, scene = rendered_frame(task, i, seed, real_mugs)
        if (ci, pi) not in sims:
            sims[ci, pi] = PlacementSimulator(meshes[child_cat], meshes[parent_cat], cfg)
        t0 = time.perf_counter()
        try:
            result = pipeline.place(scene.frame, PlaceRequest(child=child_cat, parent=parent_cat))
        except PlacementError as exc:
            out["rendered"].append((False, False, f"not found ({exc.field})"))
            out["rendered/s"].append(time.perf_counter() - t0)
            print(f"{task} rendered {i}: {exc}", flush=True)
            continue
        out["rendered/s"].append(time.perf_counter() - t0)
        motion = camera @ result.motion.as_array() @ np.linalg.inv(camera)  # world frame
        target = motion @ child_obj.pose
        trial = sims[ci, pi].trial(parent_obj.pose, target)
        overlap = _overlap_m(meshes[child_cat], target, meshes[parent_cat], parent_obj.pose)
        out["rendered"].append((trial.success, trial.success and overlap <= CLEAR_M, trial.reason))
        print(f"{task} rendered {i}: {out['rendered'][-1]}", flush=True)
    return out


def _rates(trials: list[tuple[bool, bool, str]]) -> list[str]:
    """Cells for (placed, placed and clear, reason) trials: both rates with 95% Wilson
    intervals, then the failures counted by reason."""
    cells = []
    for col in (0, 1):
        k, n = sum(t[col] for t in trials), len(trials)
        lo, hi = wilson(k, n)
        cells.append(f"{100 * k / n:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}]")
    fails: dict[str, int] = defaultdict(int)
    for t in trials:
        if not t[0]:
            fails[t[2]] += 1
    return [*cells, ", ".join(f"{v} {k}" for k, v in sorted(fails.items())) or "-"]


CLEAN_COLUMNS = [
    "task", "meshes", "child", "IW", "IW clear", "IW failures", "refined", "refined clear",
    "refined failures", "ms", "fit s",
]  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--rendered-trials", type=int, default=30, help="trials per task from rendered frames"
    )
    parser.add_argument(
        "--no-real-mugs", action="store_true", help="skip the rows with the real mug meshes"
    )
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    rows, rendered_rows = [], []
    mesh_sets = [("procedural", False)]
    if real_mug_paths() and not args.no_real_mugs:
        mesh_sets.append(("REAL mugs", True))
    for meshes, real in mesh_sets:
        for task in args.tasks.split(","):
            if real and task not in MUG_TASKS:
                continue
            if args.rendered_trials > 0:
                rend = run_task_rendered(task, args.rendered_trials, args.seed, real)
                res = rend["rendered"]
                rendered_rows.append(
                    [task, meshes, len(res), *_rates(res), f"{np.median(rend['rendered/s']):.1f}"]
                )
                print(table(RENDERED_COLUMNS, rendered_rows[-1:]), flush=True)
            if args.trials <= 0:
                continue
            out = run_task(task, args.trials, args.seed, real)
            for setting in ("upright", "tilted"):
                row: list[object] = [task, meshes, setting]
                for method in ("transfer", "refined"):
                    row += _rates(out[f"{setting}/{method}"])
                ms = f"{np.median(out[f'{setting}/transfer/ms']):.1f} / "
                row.append(ms + f"{np.median(out[f'{setting}/refined/ms']):.0f}")
                row.append(f"{np.median(out[f'{setting}/fit_s']):.2f}")
                rows.append(row)
                print(table(CLEAN_COLUMNS, [row]), flush=True)
    body = f"""## Placement (SYNTHETIC, pybullet): `bench/placement.py`

{machine()}. Held-out instances: procedural ({INSTANCES} of each category, seeds from the held-out
range), and for the tasks with a mug the REAL mug meshes of ../shared/data/meshes/mugs_train in
its place (20 scanned mugs the bundled model never saw; the other object procedural). Clean
full clouds (2,000 points, 1 mm noise), one bundled demonstration per task, {args.trials} trials
per task, mesh set and child setting, seed {args.seed}. "IW" is the transfer alone (as the
original), "refined" adds the overlap refinement; "clear" also needs the real meshes to overlap
by at most {CLEAR_M * 1000:.0f} mm at release. Rates with 95% Wilson intervals; ms: placement
prediction after the fits, median (transfer / transfer + refinement); fit s: both fits, median.
The original's figures (its own simulation, one demonstration, upright / tilted): mug on tree
86 / 83, bowl on mug 82 / 84, bottle in box 62 / 60. Since 2026-12-21 the child collides
through finer convex parts (V-HACD at 1,000,000 voxels: at the grasping default a mug's handle
hole was shut): figures before that date were measured in a simulation that failed mugs hung
right, and compare with these only roughly. Since the evening of 2026-12-21 a child touching
the table at the end fails ("on the table"): before, a mug fallen against the tree's base or a
bowl slid off the mug's rim and leaning on it counted as placed (on 30 rendered frames: 3 mugs,
6 bowls). Since the afternoon of 2026-12-22 a child put on its parent's axis (bowl, bottle) is
let go 1 cm above where the fitted shapes touch (bowls: 93 / 97% from clean clouds and 73%
rendered before; REAL mugs 97 / 80% and 87%). Since 2026-12-25 both objects collide through
convex parts one connected component at a time, a convex one its own hull (a tree's base, post
and branches exact: V-HACD's parts stood up to 2.6-3.3 mm proud of them, a branch up to 6 mm
thicker), and a bottle's tilt is its own axis against the world's (not its turn since it was
let go). The rows of 2026-12-24 23:01 in the simulation before: mug on tree IW 77 / 80%,
refined 90 / 70%; bowl on mug IW 90 / 87%; REAL mugs on the tree IW 90 / 97%, refined 90 / 93%;
rendered mug on tree 67%; the other rows as now.

{table(CLEAN_COLUMNS, rows) if rows else "(not run)"}

Through the whole pipeline, from rendered frames (SYNTHETIC: our renderer and sensor model):
both objects upright on a table at random yaws, apart, a D435 at 640x480 looking down at 50
degrees from 0.9 m; `Pipeline.place` (the clutter segmenter, the two categories named, the fits,
the transfer and refinement) answers the child's motion, and the child mesh is teleported by it.
{args.rendered_trials} frames per task and mesh set; "not found": the pipeline named no child or
no parent in the frame; s: `Pipeline.place` per frame, median. The tilted child is not rendered
(it would float above the table, where the table-based perception does not look).

{table(RENDERED_COLUMNS, rendered_rows) if rendered_rows else "(not run)"}
"""
    if not args.no_write:
        write_section("placement", body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
