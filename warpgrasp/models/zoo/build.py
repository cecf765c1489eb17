"""Rebuild the bundled category models from procedural meshes: ``python -m warpgrasp.models.zoo.build``.

Deterministic: the same code gives the same files (seeds [0, TRAIN_SEEDS) of each generator).
"""

from __future__ import annotations

import argparse
import time

from tqdm import tqdm

from ..shape import procedural
from ..shape.learning import LearnConfig, learn_shape_model
from ..shape.model import ShapeModel
from . import ZOO_DIR

# Categories whose canonical shape is chosen, not searched for: a mug tree with one branch
# (seed 3, mid-sized), so that CPD carries that branch onto an instance's highest one (branch 0,
# the one the bundled placement uses) and leaves extra branches unmatched; a canonical with three
# branches warped onto a one-branch tree squeezed its post (measured on the mean shape).
CANONICAL = {"mug_tree": "3"}
# Categories an object is named as only when asked for (``classes``, or a placement's parent):
# a mug tree among the candidates of every object cost a name on the annotated real frames
# (22 -> 21 of 30 right) and time, and no real frame has one.
NOT_NAMED_BY_DEFAULT = {"mug_tree"}
# Categories whose real instances are round across their up axis, so that a fit keeps its two
# horizontal scales equal (inference.round_scale_tie). Not bottles: real ones are often oval
# (a mustard bottle's fit is 1.6:1; tied, both annotated ones lost their name). Measured on
# the annotated real frames with these free: can fits 1.3-1.7:1 and a cup's 8.6:1, and an
# 82-85 mm grasp across a 107 mm wipes canister, along the view where its depth was unseen.
ROUND_SECTION = {"bowl", "can", "cup", "plate"}


def _set_code_metadata(model: ShapeModel, category: str) -> None:
    """The metadata this file's tables decide (size prior, named by default, round section),
    written by a full build and by --priors-only alike."""
    model.metadata["size_prior_m"] = {
        k: list(v) for k, v in procedural.SIZE_PRIORS[category].items()
    }
    model.metadata["named_by_default"] = category not in NOT_NAMED_BY_DEFAULT
    model.metadata["round_section"] = category in ROUND_SECTION


def build(categories: list[str], num_meshes: int = procedural.TRAIN_SEEDS) -> None:
    for category in categories:
        t0 = time.perf_counter()
        meshes = [procedural.generate(category, seed) for seed in range(num_meshes)]
        with tqdm(total=num_meshes, desc=f"learn {category}", unit="mesh") as bar:

            def progress(done: int, total: int, stage: str) -> None:
                bar.total = total
                bar.n = done
                bar.set_postfix_str(stage.split(" (")[0])
                bar.refresh()

            config = LearnConfig(canonical=CANONICAL.get(category, LearnConfig().canonical))
            model = learn_shape_model(meshes, category, config, progress=progress)
        model.metadata["procedural_seeds"] = [0, num_meshes]
        model.metadata["learn_seconds"] = round(time.perf_counter() - t0, 1)
        _set_code_metadata(model, category)
        out = model.save(ZOO_DIR / f"{category}.npz")
        print(
            f"{category}: {out} ({out.stat().st_size / 1e6:.2f} MB, {time.perf_counter() - t0:.0f} s)"
        )


def write_priors(categories: list[str]) -> None:
    """Rewrite the metadata of this file's tables (``_set_code_metadata``) in the bundled
    models, leaving the learned arrays as they are (no relearning)."""
    from . import load_model

    for category in categories:
        model = load_model(category)
        _set_code_metadata(model, category)
        out = model.save(ZOO_DIR / f"{category}.npz")
        print(f"{category}: size prior {model.metadata['size_prior_m']} -> {out}")


def build_demos(categories: list[str]) -> None:
    """Write the bundled demonstrations of each category to models/zoo/demos/."""
    from . import load_model
    from .demos import DEMO_DIR, build_bundled

    DEMO_DIR.mkdir(exist_ok=True)
    for category in categories:
        for old in DEMO_DIR.glob(f"{category}.*.npz"):
            old.unlink()
        demos = build_bundled(load_model(category))
        for demo in demos:
            demo.save(DEMO_DIR / f"{demo.name}.npz")
        print(
            f"{category}: {len(demos)} demonstrations ({', '.join(sorted({d.name.split('@')[0] for d in demos}))})"
        )


def build_place_demos() -> None:
    """Write the bundled placement demonstrations to models/zoo/place_demos/."""
    from . import load_model
    from .place_demos import PLACE_DEMO_DIR, TASKS, build_bundled_placement

    PLACE_DEMO_DIR.mkdir(exist_ok=True)
    for task, (child, parent) in TASKS.items():
        demo = build_bundled_placement(task, load_model(child), load_model(parent))
        demo.save(PLACE_DEMO_DIR / f"{task}.npz")
        print(f"{task}: {demo.num_points} contact points")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("categories", nargs="*", default=sorted(procedural.GENERATORS))
    parser.add_argument("--meshes", type=int, default=procedural.TRAIN_SEEDS)
    parser.add_argument("--demos-only", action="store_true", help="rebuild the demonstrations only")
    parser.add_argument(
        "--priors-only",
        action="store_true",
        help="rewrite the models' size priors and round-section flags only",
    )
    args = parser.parse_args()
    if args.priors_only:
        write_priors(args.categories)
        return
    if not args.demos_only:
        build(args.categories, args.meshes)
    build_demos(args.categories)
    build_place_demos()


if __name__ == "__main__":
    main()
