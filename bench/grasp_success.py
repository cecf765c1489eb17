"""Closed-loop grasp success in simulation, side by side: interaction-warped grasps (the full
pipeline's ranking), our model-free fallback alone, and a naive baseline (top-down at the cloud
centroid across the narrow axis).

Scenes: held-out procedural instances of every bundled category plus a few other shapes, upright
on a table at random yaws, rendered to RGB-D by the D435-like camera of warpgrasp.synthetic
(640x480 and 1280x720 alternately; quantised depth, distance-scaled noise, missing edge depth).
Each object's grasps are executed in pybullet (warpgrasp.simulation: floating Robotiq 2F-85
geometry with coupled fingers, 60 N per finger, rubber pads of friction 1.0), lifted 10 cm and
held 2 s; success = the object stays in the gripper (both pads on it, off the table, still).

With ``--meshes household`` the scenes are made of the REAL household-object meshes in
../shared/data/meshes/household instead (YCB-derived scans: cans, bottles, boxes lying flat, a
mug, a cup, bowls, plates, and a pitcher outside the categories), each in its resting pose; none
of them was used to learn a model or set a parameter of the grasp stage.

    python bench/grasp_success.py [--scenes 24] [--seed 0] [--meshes procedural|household] [--no-report]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from functools import cache
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import REPORT, SHARED_DATA, chamfer_mm, machine, table, wilson, write_section
from warpgrasp.models.grasping.gripper import ROBOTIQ_2F85, grasp_frame
from warpgrasp.models.shape.procedural import HELD_OUT_SEED_START
from warpgrasp.models.zoo import available, load_model
from warpgrasp.pipelines.grasp import GraspStage
from warpgrasp.pipelines.predict import Pipeline, _near
from warpgrasp.pipelines.shape import ShapedObject
from warpgrasp.results import PredictOptions
from warpgrasp.simulation import GraspSimulator
from warpgrasp.synthetic import (
    D435_640,
    D435_1280,
    OTHER_SHAPES,
    look_at,
    make_object,
    place_objects,
    render,
)

METHODS = ("warped", "warped_top3", "fallback", "naive")
YAW_PERIOD = {"mug": 360.0, "box": 180.0, "open_box": 180.0}  # others: symmetric about z


def heading_deg(mesh: trimesh.Trimesh, category: str) -> float:
    """Which way an object faces about world z (degrees), read off its mesh alone, so that a
    fitted mesh and a true one compare whatever frame either was made in: a mug's handle (from
    its body's axis to the outermost 1% of its surface in plan), a box's long side
    (the main axis of its surface in plan). Pose axes compare only meshes made in one frame: a
    scanned mug's handle is wherever its scan put it (the household mug read 126-148 degrees
    off on every fit by its pose)."""
    xy = trimesh.sample.sample_surface(mesh, 20_000, seed=0)[0][:, :2]
    if category == "mug":
        # the body's axis: the centroid of all but the farthest tenth (the handle pulls the
        # plain centroid its way; a per-axis median would turn with the frame)
        centre = xy.mean(axis=0)
        far = np.linalg.norm(xy - centre, axis=1)
        off = xy - xy[far < np.percentile(far, 90)].mean(axis=0)
        r = np.linalg.norm(off, axis=1)
        out = off[r >= np.percentile(r, 99)].mean(axis=0)
        return float(np.degrees(np.arctan2(out[1], out[0])))
    _, vecs = np.linalg.eigh(np.cov((xy - xy.mean(0)).T))
    return float(np.degrees(np.arctan2(vecs[1, -1], vecs[0, -1])))


HANDLE_IN_VIEW = 0.25  # share of a mug's handle surface near the observed cloud: "in view"


def handle_seen(mesh: trimesh.Trimesh, cloud: np.ndarray, near_m: float = 0.004) -> float:
    """How much of a mug's handle the camera saw: the share of its surface (the mesh's surface
    on the handle's side standing out of the body by 3 mm, slice by 1 cm slice of height) with
    an observed point (``cloud`` (P, 3), world frame) within ``near_m``. The issue asks for the
    yaw where the handle is in view; from behind the body no fit can tell where it points."""
    from scipy.spatial import cKDTree

    pts = trimesh.sample.sample_surface(mesh, 20_000, seed=0)[0]
    heading = np.radians(heading_deg(mesh, "mug"))
    toward = np.array([np.cos(heading), np.sin(heading)])
    xy = pts[:, :2]
    far = np.linalg.norm(xy - xy.mean(axis=0), axis=1)
    off = xy - xy[far < np.percentile(far, 90)].mean(axis=0)  # from the body's axis
    r = np.linalg.norm(off, axis=1)
    cos = off @ toward / np.maximum(r, 1e-9)
    slab = np.floor((pts[:, 2] - pts[:, 2].min()) / 0.01).astype(int)
    handle = np.zeros(len(pts), bool)
    for k in np.unique(slab):
        here = slab == k
        back = here & (cos < 0.0)  # the body's wall opposite the handle: its radius there
        if back.sum() < 10:
            continue
        handle |= here & (cos > 0.5) & (r > np.percentile(r[back], 95) + 0.003)
    if handle.sum() < 20 or len(cloud) == 0:
        return 0.0
    return float((cKDTree(cloud).query(pts[handle])[0] <= near_m).mean())


def yaw_error_deg(fitted: trimesh.Trimesh, true: trimesh.Trimesh, category: str) -> float:
    """The angle between the two meshes' :func:`heading_deg`, modulo the category's period."""
    d = heading_deg(fitted, category) - heading_deg(true, category)
    p = YAW_PERIOD[category]
    return float(abs((d + p / 2) % p - p / 2))


RIM_GRASPABLE = {"mug", "cup", "bowl", "plate", "open_box"}  # thin walls fit any stroke


def graspable(mesh, category: str, stroke: float = ROBOTIQ_2F85.stroke_m) -> bool:
    """Can a parallel gripper of this stroke hold it at all: by a rim or wall, or across the
    narrowest horizontal width of some 1 cm slice (a bottle's neck counts), with 5 mm of
    clearance? Wide cans and big boxes cannot."""
    if category in RIM_GRASPABLE:
        return True
    pts = np.asarray(mesh.sample(20000, seed=0))
    angles = np.linspace(0, np.pi, 90, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], 1)  # (90, 2)
    z = pts[:, 2]
    for lo in np.arange(z.min() + 0.005, z.max() - 0.005, 0.01):
        band = pts[(z >= lo) & (z < lo + 0.01), :2]
        if len(band) >= 30:
            proj = band @ dirs.T
            if float((proj.max(0) - proj.min(0)).min()) <= stroke - 0.005:
                return True
    return False


def naive_grasp(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    """Top-down at the observed cloud's centroid, closing across its narrow horizontal axis."""
    centred = points - points.mean(0)
    flat = centred - np.outer(centred @ up, up)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    narrow = vt[1] - (vt[1] @ up) * up
    narrow /= np.linalg.norm(narrow)
    span = flat @ narrow
    width = float(span.max() - span.min()) + 0.01
    return grasp_frame(-up, narrow, points.mean(0)), min(width, ROBOTIQ_2F85.stroke_m)


# The household meshes' categories (first) and the other names a user would accept; the pitcher
# is in none. The "cup" has a handle (its top view reaches 6 cm out on one side, 4 elsewhere).
HOUSEHOLD = {
    "bleach_bottle": ("bottle",),
    "bowl": ("bowl",),
    "cracker_box_lying": ("box",),
    "cup": ("cup", "mug"),
    "mug": ("mug",),
    "mustard_bottle": ("bottle",),
    "pitcher": ("pitcher",),
    "plate": ("plate",),
    "potted_meat_can": ("can", "box"),
    "pudding_box_lying": ("box",),
    "shampoo_bottle_lying": ("bottle",),
    "small_bowl": ("bowl",),
    "small_plate": ("plate",),
    "sugar_box_lying": ("box",),
    "tomato_soup_can": ("can",),
}
HOUSEHOLD_DIR = SHARED_DATA / "meshes" / "household"


@cache
def household_mesh(name: str):
    """A household mesh by file stem, read once (place_objects moves a copy). The files rest
    on z = 0, centred in x and y."""
    return trimesh.load(HOUSEHOLD_DIR / f"{name}.ply", force="mesh")


@cache  # each model file read once a run, not at every call
def named_categories() -> tuple[str, ...]:
    """The bundled categories `POST /predict` names by default: not the mug tree, learned for
    placement and fitted only when asked for (models/zoo/build.py). Since it was learned
    (2026-12-16) the scenes drew it as a seventh of their objects, none named or grasped, and
    the other categories' draws changed with it; the scenes are what they were before again."""
    return tuple(n for n in available() if load_model(n).metadata.get("named_by_default", True))


def scene_categories(
    n_scenes: int, rng: np.random.Generator, names: list[str] | None = None
) -> list[list[str]]:
    """Three objects a scene, cycling through every name evenly (default: every category
    named by default and every other shape)."""
    names = names or [*named_categories(), *OTHER_SHAPES]
    order = [names[i % len(names)] for i in range(3 * n_scenes)]
    rng.shuffle(order)
    return [order[3 * i : 3 * i + 3] for i in range(n_scenes)]


def run(n_scenes: int, seed: int, only: set[int] | None = None, meshes: str = "procedural") -> dict:
    torch.set_num_threads(2)
    rng = np.random.default_rng(seed)
    models = {n: load_model(n) for n in available()}
    pipeline = Pipeline(models)
    fallback = GraspStage({})
    trials: list[dict] = []
    frame_seconds = []
    household = meshes == "household"
    names = sorted(HOUSEHOLD) if household else None
    # each household mesh is one real object: place_objects' seed has nothing to draw
    make = (lambda name, _seed: household_mesh(name)) if household else make_object
    for s, cats in enumerate(scene_categories(n_scenes, rng, names)):
        camera = D435_640 if s % 2 == 0 else D435_1280
        for attempt in range(20):  # three big objects may not fit the table: draw again
            try:
                objects = place_objects(
                    cats, rng, seed_base=HELD_OUT_SEED_START + 1000 * s + 50 * attempt, make=make
                )
                break
            except RuntimeError:
                continue
        else:
            raise RuntimeError(f"scene {s}: could not place {cats} on the table")
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(45, 65))
        dist = rng.uniform(0.6, 0.8)
        eye = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        scene = render(objects, camera, look_at(eye, np.array([0.0, 0.0, 0.03])), rng)
        if only is not None and s not in only:
            continue  # drawn all the same, so that the scenes asked for are the same ones
        frame = scene.frame
        t0 = time.perf_counter()
        result = pipeline.predict(frame, PredictOptions(include_mask=True, seed=seed))
        frame_seconds.append(time.perf_counter() - t0)
        # the same clouds and table again, for the other two methods (nothing they could not see)
        seen = pipeline.perception(frame, None, None)
        cam_to_world = scene.camera_pose
        assert seen.plane is not None, "no table found"
        up_c, offset = seen.plane.normal, seen.plane.offset
        scene_pts = pipeline._scene_points(frame, up_c, offset)
        sim = GraspSimulator([o.mesh for o in objects])
        matched: dict[int, int] = {}
        for i, obj in enumerate(result.objects):
            mask = obj.mask.decode()
            labels = scene.masks[mask]
            labels = labels[labels >= 0]
            if labels.size == 0:
                continue
            gt = int(np.bincount(labels).argmax())
            iou = (mask & (scene.masks == gt)).sum() / (mask | (scene.masks == gt)).sum()
            if iou > 0.5 and gt not in matched.values():
                matched[i] = gt
        for k, so in enumerate(objects):
            accepted = HOUSEHOLD[so.category] if household else (so.category,)
            category = accepted[0]
            row: dict = {
                "scene": s,
                "category": category,
                "accepted": list(accepted),
                "object": so.category,
                "camera": camera.width,
                "graspable": graspable(so.mesh, category),
            }
            i = next((i for i, g in matched.items() if g == k), None)
            if i is None:
                row.update({m: False for m in METHODS}, found=False)
                trials.append(row)
                continue
            obj, cloud = result.objects[i], seen.objects[i]
            row.update(found=True, label=obj.label)
            mesh_w = obj.mesh_trimesh().apply_transform(cam_to_world)
            row["chamfer_mm"] = chamfer_mm(mesh_w.sample(3000), so.mesh.sample(3000))
            row["centre_err_mm"] = 1000 * float(
                np.linalg.norm(mesh_w.bounds.mean(0) - so.mesh.bounds.mean(0))
            )
            if category in YAW_PERIOD and obj.label == category:
                row["yaw_err_deg"] = yaw_error_deg(mesh_w, so.mesh, category)
            if category == "mug":
                world = cloud.points @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
                row["handle_seen"] = handle_seen(so.mesh, world)
                if row["handle_seen"] < HANDLE_IN_VIEW and "cup" not in row["accepted"]:
                    # what the frame shows is a cup: the annotated real frames accept "cup"
                    # for a mug whose handle is hidden, and so does this count
                    row["accepted"] = [*row["accepted"], "cup"]

            def execute(
                method: str, pose_c: np.ndarray, width: float, k=k, row=row, sim=sim, T=cam_to_world
            ) -> bool:
                out = sim.trial(k, T @ pose_c, width)
                row.setdefault("reasons", {}).setdefault(method, out.reason)
                row.setdefault("executed", {}).setdefault(method, [])
                row["executed"][method].append({"pose": (T @ pose_c).tolist(), "width": width})
                return out.success

            warped = [(g.pose.as_array(), g.width_m, g.source) for g in obj.grasps]
            row["warped_source"] = warped[0][2] if warped else None
            row["warped"] = bool(warped) and execute("warped", warped[0][0], warped[0][1])
            row["warped_top3"] = row["warped"] or any(
                execute("warped_top3", p, w) for p, w, _ in warped[1:3]
            )
            others = scene_pts[~_near(scene_pts, cloud.points)]
            view = cloud.points.mean(0) / np.linalg.norm(cloud.points.mean(0))
            fb = fallback.grasps(ShapedObject(cloud, "unknown", None), others, up_c, offset, view)
            row["fallback"] = bool(fb) and execute("fallback", fb[0].pose, fb[0].width_m)
            pose_n, width_n = naive_grasp(cloud.points, up_c)
            row["naive"] = execute("naive", pose_n, width_n)
            for m, grasps in (("warped", warped), ("fallback", fb)):
                if not grasps:
                    row.setdefault("reasons", {})[m] = "no grasp"
            trials.append(row)
        done = sum(1 for t in trials if t.get("found"))
        print(
            f"scene {s + 1}/{n_scenes} ({camera.width}px, {', '.join(cats)}): "
            f"{frame_seconds[-1]:.1f} s; so far warped {sum(t['warped'] for t in trials)}/"
            f"{len(trials)}, naive {sum(t['naive'] for t in trials)}/{len(trials)} "
            f"({done} found)",
            flush=True,
        )
    return {
        "trials": trials,
        "frame_seconds": frame_seconds,
        "seed": seed,
        "scenes": n_scenes,
        "meshes": meshes,
    }


def summarise(data: dict) -> tuple[list[list[object]], dict[str, dict[str, float]]]:
    by_cat: dict[str, list[dict]] = defaultdict(list)
    for t in data["trials"]:
        by_cat[t["category"]].append(t)
    rows, rates = [], {}
    categories = named_categories()
    outside = {t["category"] for t in data["trials"]} - set(categories)
    for cat in [*categories, *sorted(outside), "all bundled", "all"]:
        if cat == "all":
            every = data["trials"]
        elif cat == "all bundled":
            every = [t for t in data["trials"] if t["category"] not in outside]
        else:
            every = by_cat.get(cat, [])
        ts = [t for t in every if t["graspable"]]  # rates over objects a 2F-85 can hold
        if not ts:
            continue
        n = len(ts)
        cells: list[object] = [cat, f"{n} of {len(every)}", sum(t["found"] for t in ts)]
        rates[cat] = {}
        for m in METHODS:
            k = sum(bool(t[m]) for t in ts)
            lo, hi = wilson(k, n)
            rates[cat][m] = k / n
            cells.append(f"{100 * k / n:.0f}% [{100 * lo:.0f}–{100 * hi:.0f}]")
        ch = [t["chamfer_mm"] for t in ts if "chamfer_mm" in t]
        ce = [t["centre_err_mm"] for t in ts if "centre_err_mm" in t]
        ye = [t["yaw_err_deg"] for t in ts if "yaw_err_deg" in t]
        named = [t for t in ts if t.get("found")]
        right = sum(t.get("label") in t.get("accepted", [t["category"]]) for t in named)
        cells += [
            f"{np.mean(ch):.1f}" if ch else "-",
            f"{np.mean(ce):.1f}" if ce else "-",
            f"{np.median(ye):.0f}" if ye else "-",
            f"{right}/{len(named)}" if cat not in outside else "-",
        ]
        rows.append(cells)
    return rows, rates


def mug_yaw_line(trials: list[dict]) -> str:
    """The mugs' yaw error split by whether their handle was in view (``handle_seen``)."""
    mugs = [t for t in trials if "yaw_err_deg" in t and "handle_seen" in t]
    seen = [t["yaw_err_deg"] for t in mugs if t["handle_seen"] >= HANDLE_IN_VIEW]
    hidden = [t["yaw_err_deg"] for t in mugs if t["handle_seen"] < HANDLE_IN_VIEW]

    def med(v: list[float]) -> str:
        return f"median {np.median(v):.0f}° (max {max(v):.0f}°)" if v else "none"

    return (
        f"Mugs named right, yaw error with the handle in view (at least {HANDLE_IN_VIEW:.0%} of "
        f"its surface within 4 mm of the observed cloud): {med(seen)} over {len(seen)}; with it "
        f"hidden: {med(hidden)} over {len(hidden)}."
    )


def plot(rates: dict[str, dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = [c for c in rates if c != "all"]
    x = np.arange(len(cats))
    fig, ax = plt.subplots(figsize=(11, 3.6))
    for j, m in enumerate(METHODS):
        ax.bar(x + (j - 1.5) * 0.2, [100 * rates[c][m] for c in cats], 0.2, label=m)
    ax.set_xticks(x, cats, rotation=30, ha="right")
    ax.set_ylabel("grasp success (%)")
    ax.set_ylim(0, 105)
    ax.axhline(90, color="grey", lw=0.8, ls="--")
    ax.legend(ncol=4, fontsize=8, loc="lower right")
    ax.set_title("Top-1 grasp success in simulation (lift 10 cm, hold 2 s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-report", action="store_true")
    ap.add_argument("--json", help="also write every trial (with the grasps executed) here")
    ap.add_argument("--only", type=int, nargs="+", help="run only these scene numbers (debugging)")
    ap.add_argument(
        "--meshes",
        choices=("procedural", "household"),
        default="procedural",
        help="held-out procedural instances, or the REAL household meshes of ../shared/data",
    )
    args = ap.parse_args()
    if args.meshes == "household" and not HOUSEHOLD_DIR.is_dir():
        print(f"no household meshes at {HOUSEHOLD_DIR}: nothing to measure")
        return
    t0 = time.perf_counter()
    data = run(args.scenes, args.seed, set(args.only) if args.only else None, args.meshes)
    rows, rates = summarise(data)
    header = ["category", "graspable objects", "found", "warped top-1", "warped top-3", "fallback top-1",
              "naive top-1", "Chamfer mm", "centre err mm", "yaw err deg", "named right"]  # fmt: skip
    text = table(header, rows)
    print(text)
    yaw_line = mug_yaw_line(data["trials"])
    print(yaw_line)
    if args.json:
        Path(args.json).write_text(json.dumps(data, indent=1))
    if args.no_report or args.only:
        return
    import pybullet

    sources = [t.get("warped_source") for t in data["trials"] if t.get("found")]
    geo = sum(bool(s) and s.startswith("geometric") for s in sources)
    fs = np.array(data["frame_seconds"])
    if args.meshes == "household":
        plot(rates, REPORT.parent / "grasp_success_household.png")
        write_section(
            "grasp_success_household",
            f"""## Grasp success in simulation on REAL household meshes (`bench/grasp_success.py --meshes household`)

{machine()}; pybullet API {pybullet.getAPIVersion()}; seed {args.seed}; {args.scenes} scenes of
three of the 15 REAL household-object meshes in `../shared/data/meshes/household` (YCB-derived
scans, each in its resting pose: boxes and a shampoo bottle lying flat), drawn evenly, at random
places and yaws, rendered and simulated exactly as in the procedural section above. None of these
meshes was used to learn a model or tune the pipeline: the whole set is held out. Their
categories are the names in the table (the meat tin counts as a can, the pitcher is outside every
category; a mug with its handle out of view counts as named right as a cup too). Rates over
the objects a 2F-85 can hold, with 95% Wilson intervals; "warped" is the pipeline's top-ranked
grasp ({geo} of {len(sources)} top-1 grasps from the model-free sampler).

{text}

{yaw_line}

Time per frame: median {np.median(fs):.1f} s, max {fs.max():.1f} s. Whole run:
{time.perf_counter() - t0:.0f} s.

![grasp success per category, household meshes](grasp_success_household.png)
""",
        )
        return
    png = REPORT.parent / "grasp_success.png"
    plot(rates, png)
    write_section(
        "grasp_success",
        f"""## Grasp success in simulation (`bench/grasp_success.py`)

{machine()}; pybullet API {pybullet.getAPIVersion()}; seed {args.seed}; {args.scenes} scenes of
three objects (held-out procedural seeds from {HELD_OUT_SEED_START}, plus {", ".join(OTHER_SHAPES)}
as objects outside the categories), 640x480 and 1280x720 frames alternately. Success = the object
stays in the gripper through a 10 cm lift and a 2 s hold: both pads still on it, off the table,
and moving under 1 cm during the hold (pybullet with 200 solver iterations, floating Robotiq
2F-85 geometry with coupled fingers, 60 N per finger, pad friction 1.0 with torsional friction,
objects at the density of water). An object the perception missed (hidden behind another, or
mostly outside the image) counts as a failure for every method. Rates with 95% Wilson intervals; "warped" is the pipeline's own top-ranked grasp
({geo} of {len(sources)} top-1 grasps came from the geometric fallback because no transferred grasp
was feasible or the fit was poor); "fallback" ranks only our model-free antipodal grasps; "naive"
closes top-down at the observed centroid across the narrow axis. Rates are over the objects a
2F-85 can hold at all (by a rim or wall, or across a horizontal width under 80 mm): the
generators also make cans and boxes wider than the 85 mm stroke, which no grasp can lift; they
stay in the scenes as obstacles and are counted in the "graspable objects" column. Chamfer (fitted mesh vs true
mesh), centre error (their box centres) and yaw error (mugs and boxes, modulo symmetry, when named
right) are means / medians over the objects found. A mug whose handle is out of view (under
{HANDLE_IN_VIEW:.0%} of its surface near the observed cloud) is named right as a mug or a cup, as
on the annotated real frames.

{text}

{yaw_line}

Time per frame (perception, naming, fitting, grasps): median {np.median(fs):.1f} s, max
{fs.max():.1f} s. Whole run: {time.perf_counter() - t0:.0f} s.

![grasp success per category](grasp_success.png)
""",
    )


if __name__ == "__main__":
    main()
