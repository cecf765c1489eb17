"""Naming by fitting with stub fitters (fast tier): the shape stage's rules on scripted fit
qualities, without running a fit. Who is shortlisted, who gets refined, when a poor fit
searches again, when an object is unknown, and which score it gets. The real fits are
tested in test_inference.py and on scenes in test_perception.py / the benches."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines import shape as shape_stage
from warpgrasp.pipelines.clouds import ObjectCloud
from warpgrasp.pipelines.shape import NamingConfig, ShapeStage

UP = np.array([0.0, 0.0, 1.0])
CATEGORIES = ("mug", "can", "bowl", "box")


@dataclass
class StubFit:
    """What naming reads of a fit: how far the observed points are from the fitted model."""

    observed_chamfer_m: float
    category: str
    stage: str


class ScriptedFits:
    """Stands in for ``fit_batch``: each (category, stage) gets the quality in ``script`` (mm;
    stage: quick, refine or search), 9 mm when unscripted; every call is recorded."""

    def __init__(self, stage: ShapeStage, script: dict[tuple[str, str], float]):
        self.names = {id(f): name for name, f in stage.fitters.items()}
        self.script = script
        self.calls: list[tuple[str, str]] = []

    def __call__(
        self, fitters, clouds, up, config, init=None, free_space=None, rivals=None, support=None
    ):
        if init is not None:
            kind = "refine"
        elif config.race_ratio is not None:  # only the naming's quick fits race
            kind = "quick"
        else:
            kind = "search"
        out = []
        for f in fitters:
            name = self.names[id(f)]
            self.calls.append((name, kind))
            out.append(StubFit(self.script.get((name, kind), 9.0) / 1000, name, kind))
        return out


# the naming's rules alone: the yaw sweep and the unseen handle's turn after it (which read the
# fits' poses) are tested with real fits in test_yaw_sweep.py
NO_SWEEP = NamingConfig(yaw_sweep=1, hidden_handle_ratio=None)


@pytest.fixture(scope="module")
def stage() -> ShapeStage:
    return ShapeStage({c: load_model(c) for c in CATEGORIES}, naming=NO_SWEEP)


def object_of_size(height: float, width: float, label: str = "unknown") -> ObjectCloud:
    """A cloud standing on the plane z = 0, ``height`` tall and ``width`` wide."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-width / 2, -width / 2, 0.0], [width / 2, width / 2, height], (400, 3))
    pts[0, 2], pts[1, 2] = height, 0.0
    return ObjectCloud(pts, np.zeros((4, 4), bool), (0, 0, 1, 1), label)


def run(stage, monkeypatch, script, objects, classes=None):
    fits = ScriptedFits(stage, script)
    monkeypatch.setattr(shape_stage, "fit_batch", fits)
    return stage.shape_many(objects, UP, 0.0, classes), fits


MUG_SIZED = (0.095, 0.08)  # height, width (m): in the size priors of all four
TALL = (0.2, 0.07)  # too tall for a mug or a bowl


def test_a_clear_winner_is_the_only_one_refined(stage, monkeypatch) -> None:
    script = {("mug", "quick"): 1.0, ("can", "quick"): 2.0, ("box", "quick"): 4.0}
    script[("mug", "refine")] = 1.2
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert out.label == "mug" and out.fit.stage == "refine"
    assert [c for c, k in fits.calls if k == "refine"] == ["mug"]  # can is 2x behind: no run-off
    assert out.cloud.score == pytest.approx(np.exp(-1.2 / 3.0))


def test_a_near_tie_is_decided_by_the_refined_fits(stage, monkeypatch) -> None:
    script = {("mug", "quick"): 1.0, ("can", "quick"): 1.3, ("box", "quick"): 5.0}
    script |= {("mug", "refine"): 1.6, ("can", "refine"): 1.1}
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert sorted(c for c, k in fits.calls if k == "refine") == ["can", "mug"]
    assert out.label == "can"


def test_every_quick_fit_close_to_the_best_gets_a_full_fit(stage, monkeypatch) -> None:
    # as a real bottle's quick fit came third, 1.13x the best: its full fit named it
    script = {("mug", "quick"): 1.0, ("can", "quick"): 1.1, ("box", "quick"): 1.2}
    script |= {("mug", "refine"): 1.5, ("can", "refine"): 1.6, ("box", "refine"): 0.9}
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert sorted(c for c, k in fits.calls if k == "refine") == ["box", "can", "mug"]
    assert out.label == "box"


def test_the_run_off_takes_the_best_finalists_and_stops_at_the_cap() -> None:
    naming = NamingConfig(runoff_ratio=1.25, max_finalists=3)
    quick = {"mug": 1.0e-3, "can": 1.1e-3, "box": 1.2e-3, "bowl": 1.24e-3, "plate": 2.0e-3}
    assert shape_stage.finalists_of(quick, naming) == ["mug", "can", "box"]
    assert shape_stage.finalists_of(quick, NamingConfig(runoff_ratio=None)) == ["mug", "can"]
    far = {"mug": 1.0e-3, "can": 1.4e-3, "box": 3.0e-3}  # within clear_ratio, not the run-off
    assert shape_stage.finalists_of(far, naming) == ["mug", "can"]
    assert shape_stage.finalists_of({"mug": 1.0e-3, "can": 1.6e-3}, naming) == ["mug"]
    assert shape_stage.finalists_of({}, naming) == []


def test_a_poor_fit_searches_again_and_is_unknown_only_if_still_poor(stage, monkeypatch) -> None:
    script = {("mug", "quick"): 4.0, ("can", "quick"): 4.5, ("box", "quick"): 8.0}
    script |= {("mug", "refine"): 4.2, ("can", "refine"): 4.4, ("mug", "search"): 2.0}
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    # the object's best refined fit searches again, not every finalist: rescued fits were
    # their object's best on the annotated real frames
    assert [c for c, k in fits.calls if k == "search"] == ["mug"]
    assert out.label == "mug" and out.fit.stage == "search"
    del script[("mug", "search")]  # the search finds nothing better: unknown, scored
    (out,), _ = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert out.label == "unknown" and out.fit is None
    assert out.cloud.score == pytest.approx(np.exp(-4.2 / 3.0))
    assert out.box_extents is not None and out.box_pose is not None


def test_a_fit_far_off_is_not_searched_again(stage, monkeypatch) -> None:
    """Above retry_below_mm a full search never rescued a fit (an object of no category):
    it is unknown at once, without the search's cost."""
    script = {("mug", "quick"): 7.5, ("can", "quick"): 8.0, ("box", "quick"): 9.0}
    script |= {("mug", "refine"): 7.0, ("can", "refine"): 7.8}
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert not [c for c, k in fits.calls if k == "search"]
    assert out.label == "unknown"


def test_only_categories_of_a_plausible_size_are_tried(stage, monkeypatch) -> None:
    _, fits = run(stage, monkeypatch, {}, [object_of_size(*TALL)])
    assert {c for c, k in fits.calls if k == "quick"} == {"can", "box"}
    (out,), fits = run(stage, monkeypatch, {}, [object_of_size(2.0, 2.0)])  # a 2 m thing
    assert fits.calls == [] and out.label == "unknown" and out.cloud.score == 0.0


def test_a_detector_label_is_fitted_as_its_category_without_a_shortlist(stage, monkeypatch) -> None:
    objects = [object_of_size(*MUG_SIZED, label="coffee mug"), object_of_size(0.1, 0.1, "tv")]
    (mug, tv), fits = run(stage, monkeypatch, {("mug", "search"): 5.0}, objects)
    assert fits.calls == [("mug", "search")]  # named: no quick fits, kept even at 5 mm
    assert mug.label == "coffee mug" and mug.fit.category == "mug"
    assert tv.label == "tv" and tv.fit is None  # a class without a model


def test_the_requested_classes_limit_the_candidates(stage, monkeypatch) -> None:
    script = {("can", "quick"): 1.0, ("can", "refine"): 1.0}
    (out,), fits = run(stage, monkeypatch, script, [object_of_size(*MUG_SIZED)], ["tin", "box"])
    assert {c for c, _ in fits.calls} <= {"can", "box"} and out.label == "can"


def test_the_unknown_threshold_is_the_configured_one(monkeypatch) -> None:
    strict = ShapeStage(
        {c: load_model(c) for c in ("mug", "can")},
        naming=NamingConfig(unknown_above_mm=1.0, yaw_sweep=1),
    )
    script = {("mug", "quick"): 1.5, ("mug", "refine"): 1.5, ("mug", "search"): 1.5}
    (out,), _ = run(strict, monkeypatch, script, [object_of_size(*MUG_SIZED)])
    assert out.label == "unknown"
