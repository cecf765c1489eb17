"""Grasp benchmark: time to transfer, collision-check and rank the grasps of one fitted object
(target: under 20 ms), and how far the transferred held points land from the real surface of
held-out instances fitted from a full view (target: median under 3 mm).

    python bench/grasp_transfer.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.report import machine, table, write_section
from warpgrasp.models.grasping.demonstration import transfer
from warpgrasp.models.grasping.gripper import ROBOTIQ_2F85
from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import fit_shape
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.zoo import load_model
from warpgrasp.models.zoo.demos import load_bundled
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.grasp import GraspStage
from warpgrasp.pipelines.shape import ShapedObject


def main() -> None:
    torch.set_num_threads(2)
    up = np.array([0.0, 0.0, 1.0])
    rows = []
    for cat in ("mug", "cup", "bowl", "bottle", "can", "box", "plate"):
        model, demos = load_model(cat), load_bundled(cat)
        stage = GraspStage({cat: demos})
        dists, contact_d, times, counts = [], [], [], []
        for k in range(3):
            mesh = procedural.generate(cat, procedural.HELD_OUT_SEED_START + 40 + k)
            mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
            full = sample_surface(mesh, 3000, seed=k)
            fit = fit_shape(model, full, up=up, mode="upright", seed=k)
            for demo in demos:
                g = transfer(demo, fit.completed, ROBOTIQ_2F85)
                if g is not None:
                    # the demonstration's held points, moved rigidly by the Kabsch pose
                    held = demo.points_gripper @ g.pose[:3, :3].T + g.pose[:3, 3]
                    dists.append(float(np.median(trimesh.proximity.closest_point(mesh, held)[1])))
                    # the contacts the grasp is computed from: the warped canonical points
                    warped = fit.completed[demo.canonical_indices]
                    contact_d.append(
                        float(np.median(trimesh.proximity.closest_point(mesh, warped)[1]))
                    )
            obj = ShapedObject(ObjectCloud(full, np.zeros((2, 2), bool), (0, 0, 1, 1)), cat, fit)
            scene = np.random.default_rng(k).uniform(-0.3, 0.3, size=(3000, 3)) * [1, 1, 0.3] + [
                0,
                0,
                0.15,
            ]
            scene = scene[
                np.linalg.norm(scene[:, :2], axis=1) > 0.2
            ]  # clutter around, not on, the object
            stage.grasps(obj, scene, up, 0.0)
            t0 = time.perf_counter()
            res = stage.grasps(obj, scene, up, 0.0)
            times.append(time.perf_counter() - t0)
            counts.append(len(res))
        rows.append(
            [
                cat,
                len(demos),
                f"{np.median(contact_d) * 1000:.2f}",
                f"{np.median(dists) * 1000:.2f}",
                f"{np.median(times) * 1000:.1f}",
                f"{np.mean(counts):.1f}",
            ]
        )
        print(rows[-1], flush=True)
    text = table(
        [
            "category",
            "demonstrations",
            "warped contacts to true surface, median mm",
            "demo's held points placed by Kabsch, median mm",
            "transfer + collision + ranking per object, ms",
            "grasps kept (of max 10)",
        ],
        rows,
    )
    print(text)
    write_section(
        "grasps",
        f"""## Grasp transfer (`bench/grasp_transfer.py`)

Machine: {machine()}.
Three held-out procedural instances per category standing on a table, fitted (upright) from
3,000 points of the full surface; every bundled demonstration transferred (Kabsch on the held
points), collision-checked against the table and 2,000 clutter points, and ranked.
Targets: contact points within 3 mm of the real surface (median); under 20 ms per object.
"Warped contacts" are the fitted shape's points at the demonstration's contact indices, from
which the grasp pose and width are computed: how well the contacts land on the new object.
"Held points placed by Kabsch" are the demonstration's own contact points moved rigidly onto
them: they differ from the surface by how much the new instance differs from the demonstrated
one (a wider can), which the width then takes up as the gripper closes. The clutter starts
20 cm from each object's axis, so side grasps (can, bottle) and tilted rim grasps (plate) mostly
put the palm into it: "grasps kept" counts what survives that.

{text}
""",
    )


if __name__ == "__main__":
    main()
