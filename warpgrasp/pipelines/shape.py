"""The shape stage: name each object and fit its category model, or describe it by an oriented
box on the table when no category explains it ("unknown")."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from ..models.shape.inference import FitConfig, Mode, ShapeFit, ShapeFitter, fit_batch
from ..models.shape.model import ShapeModel
from ..models.shape.rotations import axis_angle
from ..results import FitInfo, Mesh, ObjectResult, Pose
from .clouds import ObjectCloud
from .evidence import (
    CLOSED_TOP,
    HANDLED,
    IN_VIEW_HIDDEN,
    OPEN_INSIDE,
    ROUND,
    handle_points,
    handle_seen,
    inside_share,
    observed_size,
    plane_frame_extents,
    round_footprint_ruled_out,
)

# Detector vocabulary -> bundled category (open-vocabulary names a user or Detic may use).
SYNONYMS = {
    "mug": "mug",
    "coffee mug": "mug",
    "cup": "cup",
    "glass": "cup",
    "tumbler": "cup",
    "paper cup": "cup",
    "bowl": "bowl",
    "plate": "plate",
    "dish": "plate",
    "bottle": "bottle",
    "water bottle": "bottle",
    "can": "can",
    "tin": "can",
    "soda can": "can",
    "box": "box",
    "cardboard": "box",
    "cardboard box": "box",
    "carton": "box",
    "open box": "open_box",
    "tray": "open_box",
    "bin": "open_box",
    "container": "open_box",
    "mug tree": "mug_tree",
    "mug rack": "mug_tree",
    "mug stand": "mug_tree",
}


# the cheap fit that names an object: few starts, steps and points
QUICK_FIT = FitConfig(
    mode="upright",
    starts=12,
    coarse_steps=40,
    fine_steps=20,
    survivors=2,
    observed_points=300,
    coarse_model_points=300,
    fine_model_points=1000,
    # a category 2.5x behind the object's best at a halving stops there (measured on the
    # synthetic naming scenes: named right 95/107 at 2.5 and 4, 92/107 at 1.6, 93/107 without
    # a race; shape stage 73 s in all at 2.5, 130 s without)
    race_ratio=2.5,
    final_observed_points=1000,
)


# the finalists' refinement of their quick fit, from its pose, scale and latent. At half the
# search's learning rate: Adam's first steps move every parameter by about the learning rate
# whatever its gradient, and at 0.02 that kicked converged fits away (measured on the 14
# synthetic bottles: refined fits 6.7-11.5 mm on 5 of them where the quick fit was 2.6-4.1;
# at 0.01 every one 1.5-2.6 mm). With it, 3 refined fits on the synthetic naming scenes need
# a full search again, where 16 did. 20 + 30 steps named as many right as 60 + 40 (95/107);
# 1,000 model points in its fine stage rather than 2,000 named 96/107 with a third less
# nearest-neighbour work in all (grasp success, seed 0: 88% against 86% at 2,000)
REFINE_FIT = FitConfig(
    mode="upright", coarse_steps=20, fine_steps=30, fine_model_points=1000, lr=0.01
)


# the search again for a refined fit that explains its cloud poorly: the full search's steps,
# the quick fit's points. Measured on the 16 retried fits of tabletop_00, _02, _06 and _07:
# fits within 0.2 mm of the full search's (the three it rescued below 3.5 mm still below) in
# 64% of its time; its steps, not its points, are what rescue (40 + 20 steps on the full
# search's points lost all three). The price: one box of the synthetic grasp benchmark's 47
# named objects, which the full search rescued (43/47 against 44; also with 2,000 fine points)
RETRY_FIT = FitConfig(
    mode="upright", observed_points=300, coarse_model_points=300, fine_model_points=1000
)


# the yaw sweep's short refinement from each yaw (ShapeStage.sweep_yaw): enough steps to tell
# the handle's basin (the right yaw's objective a fifth of the others'), few points
SWEEP_FIT = FitConfig(
    mode="upright", coarse_steps=10, fine_steps=10, observed_points=300, fine_model_points=500
)


def _turned(fit: ShapeFit, up: np.ndarray, angle: float) -> ShapeFit:
    """``fit`` turned by ``angle`` about the up axis through its origin."""
    if angle == 0.0:
        return fit
    pose = fit.pose.copy()
    pose[:3, :3] = axis_angle(up, angle) @ fit.pose[:3, :3]
    return replace(fit, pose=pose)


@dataclass(frozen=True)
class NamingConfig:
    quick_fit: FitConfig = QUICK_FIT
    unknown_above_mm: float = 3.5  # best quick fit's mean observed distance above this: unknown
    size_margin: float = 0.25  # relative slack on the size priors
    # ... and on their height / width: a ratio of two robust spans, which a partial view only
    # raises (it can hide width, not height); 0.25 let a 12 x 4.9 cm bowl (0.44) pass as a mug
    ratio_margin: float = 0.1
    finalists: int = 2  # candidates that get a full fit
    clear_ratio: float = 1.5  # runner-up's quick fit this much worse: only the best is refined
    # ... and every other candidate whose quick fit is within this ratio of the best, up to
    # max_finalists: quick fits this close do not order the categories (None: no more)
    runoff_ratio: float | None = 1.25
    max_finalists: int = 4
    # an object's best refined fit, above unknown_above_mm, searches again (only the best: the
    # fits a search rescued on the annotated real frames were their object's best, and every
    # finalist's search cost tabletop_00 0.46 s against 0.25 for its drill's best alone,
    # naming the same on four cloud draws and the synthetic grasp benchmark)
    retry_poor_fits: bool = True
    # ... unless it is this far off: no search brought one above 8 mm under 7.7 (measured on
    # the annotated real frames: rescued fits came from 3.6-4.7 mm; out-of-category objects
    # at 8-10 mm cost a full search each for nothing)
    retry_below_mm: float = 6.0
    retry_fit: FitConfig | None = RETRY_FIT  # the search again (None: the stage's full fit)
    # the shape cues of evidence.py (ruled_out_by_shape): an object whose inside is in view is
    # no can, box or bottle; one in full view whose footprint is elongated no can, bowl or plate
    shape_cues: bool = True
    # the finalists' refinement of their quick fit (None: the stage's full fit config)
    refine_fit: FitConfig | None = REFINE_FIT
    # an upright fit of a category with no yaw symmetry (a mug: its handle) is refined again
    # from this many yaws, evenly spaced from its own, and the lowest objective kept (0 or 1:
    # no sweep). See ShapeStage.sweep_yaw. A handle seen as a small piece has a basin about
    # 30 degrees wide: on the 30 rendered mug-on-tree frames (SYNTHETIC) 6 yaws missed it on
    # two mugs with the handle in view (85 and 60 degrees off; 3 and 2 from 12 yaws; mugs
    # over 30 degrees off 5 -> 3 of 29). The sweep took 0.35 -> 0.51 s on tabletop_00.
    yaw_sweep: int = 12
    # ... where no yaw but the fit's own is taken that puts the handle on the camera's side
    # with under this share of it near the cloud: there it would be in view. A cup's cloud
    # (no free space given) was explained that way, 0.0 of the handle seen; a handle in view
    # at the right yaw had 0.18 (a rendered mug-on-tree frame), so the bar is well below
    # handle_seen_min.
    sweep_unseen_below: float = 0.05
    sweep_fit: FitConfig = SWEEP_FIT  # the short refinement from each yaw of the sweep
    # a handled category (a mug) whose fitted handle has under this share of its points near
    # the cloud is named as its handleless twin (a cup) when that fits within the ratio
    # (None: never). See ShapeStage._handleless_twin.
    handle_seen_min: float = 0.2
    handleless_ratio: float | None = 1.5
    # a handle not in view (handle_seen under handle_seen_min) is turned to point straight
    # away from the camera, the middle of where it can hide, and refined there; kept where
    # its objective is under this many times the fit's (None: left where the fit put it).
    # Rendered mug-on-tree frames, 30 (SYNTHETIC): placed 57% without, 67% at 1.1, 73% at
    # 1.25 (the two it adds: turned fits 1.14 and 1.1-1.25 times theirs, the first fitted
    # with its handle on the camera's side, unseen). See ShapeStage.face_hidden_handles.
    hidden_handle_ratio: float | None = 1.25


@dataclass
class ShapedObject:
    """An object after the shape stage."""

    cloud: ObjectCloud
    label: str
    fit: ShapeFit | None  # None: no category explained it
    box_pose: np.ndarray | None = None  # (4, 4) oriented box on the table, for unknown objects
    box_extents: np.ndarray | None = None


def _handle_towards_camera(fit: ShapeFit, handle: np.ndarray) -> bool:
    """Does the fit's handle (``handle``: its indices in ``fit.completed``) point to the
    camera's side of its body (the camera at the cloud frame's origin)?"""
    towards = fit.completed[handle].mean(axis=0) - fit.pose[:3, 3]
    return bool(towards @ fit.pose[:3, 3] < 0.0)


def fit_score(observed_m: float) -> float:
    """How well a fit explains an object named by fitting: 1 for a perfect fit, 0.37 at 3 mm
    mean observed distance (``observed_m`` metres)."""
    return float(np.exp(-observed_m * 1000.0 / 3.0))


def support_of(obj: ObjectCloud) -> float | None:
    """The offset of the support plane ``obj`` is seen resting on (its fit stands there), or
    None (it stands on another object, or its base is hidden)."""
    return None if obj.rests_on is None else obj.rests_on.offset


def ruled_out_by_shape(
    obj: ObjectCloud, up: np.ndarray, plane_offset: float | None
) -> frozenset[str]:
    """The categories the shape cues of evidence.py rule out: no can, box or bottle where the
    inside is in view; no can, bowl or plate where the footprint is elongated, judged only
    for an object in full view (not one cut by the image's edge or another object: a plate
    half out of the image spans 3.7:1)."""
    out: frozenset[str] = frozenset()
    if plane_offset is not None:
        inside = inside_share(obj.points, up, plane_offset)
        if inside is not None and inside >= OPEN_INSIDE:
            out |= CLOSED_TOP
    if obj.hidden <= IN_VIEW_HIDDEN and round_footprint_ruled_out(obj.points, up):
        out |= ROUND
    return out


def finalists_of(quick_m: dict[str, float], naming: NamingConfig) -> list[str]:
    """The categories whose quick fits (mean observed distance, m) earn a full fit, best
    first: the best alone when the runner-up is ``clear_ratio`` behind; else the best
    ``finalists``, and any other within ``runoff_ratio`` of the best, up to ``max_finalists``.
    (Measured on the annotated real frames, four draws of their clouds: a bottle's quick fit
    ranged 3.65-4.07 mm, a box's 3.53-4.18, and ranked third once; its full fit, 2.65 mm, was
    then never run, and the box named it.)"""
    ranked = sorted(quick_m, key=lambda c: (quick_m[c], c))
    if not ranked:
        return []
    best = quick_m[ranked[0]]
    if len(ranked) > 1 and quick_m[ranked[1]] > naming.clear_ratio * best:
        return ranked[:1]  # a clear winner needs no run-off
    keep = naming.finalists
    if naming.runoff_ratio is not None:
        close = sum(quick_m[c] <= naming.runoff_ratio * best for c in ranked)
        keep = max(keep, min(close, naming.max_finalists))
    return ranked[:keep]


class ShapeStage:
    """Holds one :class:`ShapeFitter` per category model."""

    def __init__(
        self,
        models: dict[str, ShapeModel],
        fit_config: FitConfig = FitConfig(mode="upright"),
        naming: NamingConfig = NamingConfig(),
    ):
        self.fitters = {name: ShapeFitter(m, fit_config) for name, m in models.items()}
        # each handled category's handle among its model points (the handle cue's)
        self._handles = {c: handle_points(f.model) for c, f in self.fitters.items() if c in HANDLED}
        self.fit_config = fit_config
        self.naming = naming

    def category_for(self, label: str) -> str | None:
        key = label.strip().lower()
        if key in self.fitters:
            return key
        cat = SYNONYMS.get(key)
        return cat if cat in self.fitters else None

    def plausible(self, name: str, size: tuple[float, float] | None) -> bool:
        """Does an object's observed (height, width) (``observed_size``) fit the category's
        size prior (when it has one, and the size is known)?"""
        prior = self.fitters[name].model.metadata.get("size_prior_m")
        if not prior or size is None:
            return True
        m = self.naming.size_margin
        height, width = size
        h_lo, h_hi = prior["height"]
        w_lo, w_hi = prior["width"]
        sized = (
            (h_lo * (1 - m) - 0.01 <= height <= h_hi * (1 + m) + 0.01)
            and (width <= w_hi * (1 + m) + 0.01)
            and (width >= 0.4 * w_lo - 0.01)
        )
        if not sized or "height_to_width" not in prior:
            return sized
        # a bowl is deep for its width, a plate shallow: their proportions tell them apart
        r_lo, r_hi = prior["height_to_width"]
        r = self.naming.ratio_margin
        return r_lo * (1 - r) <= height / max(width, 1e-6) <= r_hi * (1 + r)

    def shape(
        self,
        obj: ObjectCloud,
        up: np.ndarray | None = None,
        plane_offset: float | None = None,
        classes: Sequence[str] | None = None,
        seed: int = 0,
    ) -> ShapedObject:
        """Label and fit one object. ``up``/``plane_offset``: the support plane n·x + d = 0."""
        return self.shape_many([obj], up, plane_offset, classes, seed)[0]

    def _fit_groups(
        self,
        jobs: list[tuple[int, str]],
        objects: list[ObjectCloud],
        up: np.ndarray | None,
        config: FitConfig,
        init: dict[tuple[int, str], ShapeFit] | None = None,
        refine: FitConfig | None = None,
    ) -> dict[tuple[int, str], ShapeFit]:
        """Run (object index, category) fits, all categories in one batched optimisation; jobs
        found in ``init`` refine that fit (with ``refine``, else ``config``), the others search
        from scratch."""
        out: dict[tuple[int, str], ShapeFit] = {}
        init = init or {}
        for warm in (False, True):
            mine = [(i, c) for i, c in jobs if ((i, c) in init) == warm]
            if not mine:
                continue
            fits = fit_batch(
                [self.fitters[c] for _, c in mine],
                [objects[i].points for i, _ in mine],
                up,
                (refine or config) if warm else config,
                [init[j] for j in mine] if warm else None,
                [objects[i].free_space for i, _ in mine],
                rivals=[i for i, _ in mine],  # the categories tried on one object race
                support=[support_of(objects[i]) for i, _ in mine],
            )
            out.update(zip(mine, fits, strict=True))
        return out

    def sweep_yaw(
        self,
        fits: dict[int, tuple[str, ShapeFit]],
        objects: list[ObjectCloud],
        up: np.ndarray,
        refine: FitConfig,
    ) -> dict[int, ShapeFit]:
        """The fits of yaw-asymmetric categories (``yaw_symmetry`` 1: a mug, its handle) tried
        from ``yaw_sweep`` yaws about the up axis through their origin: a short refinement
        (``sweep_fit``) from each, and where another yaw than the fit's own comes out lowest, a
        full refinement from there, kept if its objective beats the fit's. ``fits``: object
        index -> (category, fit); returns the fits that changed.

        Why: the quick search picks the yaw on a few hundred points, of which a mug's handle is
        a tenth, and a refinement does not leave its basin. On rendered mug-on-tree frames
        (SYNTHETIC) a handle in full view was fitted 87 degrees off, its objective 22.7e-6 m²
        against 4.0e-6 refined from the right yaw."""
        k = self.naming.yaw_sweep
        jobs = [
            (i, cat, fit)
            for i, (cat, fit) in fits.items()
            if k > 1 and self.fitters[cat].yaw_order == 1
        ]
        if not jobs:
            return {}
        turns = np.arange(k) * (2 * np.pi / k)  # the first: the fit's own yaw
        starts = [(i, cat, _turned(fit, up, a)) for i, cat, fit in jobs for a in turns]
        short = fit_batch(
            [self.fitters[c] for _, c, _ in starts],
            [objects[i].points for i, _, _ in starts],
            up,
            replace(self.naming.sweep_fit, mode="upright", seed=refine.seed),
            [f for _, _, f in starts],
            [objects[i].free_space for i, _, _ in starts],
            support=[support_of(objects[i]) for i, _, _ in starts],
        )
        moved = []  # (object, category, its fit, the short fit from the best other yaw)
        for n, (i, cat, fit) in enumerate(jobs):
            mine = short[n * k : (n + 1) * k]
            # another yaw is no handle's basin where it puts the handle, unseen, on the
            # camera's side of the body (it would be in view there): a cup's cloud, which a
            # mug explains with its handle where nothing was seen, turned to a mug that way
            losses = [
                f.loss if j == 0 or not self._unseen_in_view(cat, f, objects[i].points) else np.inf
                for j, f in enumerate(mine)
            ]
            best = int(np.argmin(losses))
            if best != 0:
                moved.append((i, cat, fit, mine[best]))
        return self._refined_from(moved, objects, up, refine, 1.0)

    def _unseen_in_view(self, category: str, fit: ShapeFit, points: np.ndarray) -> bool:
        """Does ``fit`` put its handle (a handled category's) on the camera's side of its body
        (the camera at the cloud frame's origin), where the cloud shows next to nothing of it
        (``sweep_unseen_below``)?"""
        handle = self._handles.get(category)
        if handle is None or len(handle) == 0 or not _handle_towards_camera(fit, handle):
            return False  # the cheap test first: handle_seen builds a tree of the cloud
        return handle_seen(fit.completed, handle, points) < self.naming.sweep_unseen_below

    def _refined_from(
        self,
        jobs: list[tuple[int, str, ShapeFit, ShapeFit]],
        objects: list[ObjectCloud],
        up: np.ndarray,
        refine: FitConfig,
        ratio: float,
    ) -> dict[int, ShapeFit]:
        """(object, category, its fit, a start) jobs refined from their starts, in one batch;
        the refined fits whose objective is under ``ratio`` times their fit's, by object."""
        if not jobs:
            return {}
        again = fit_batch(
            [self.fitters[c] for _, c, _, _ in jobs],
            [objects[i].points for i, _, _, _ in jobs],
            up,
            refine,
            [start for _, _, _, start in jobs],
            [objects[i].free_space for i, _, _, _ in jobs],
            support=[support_of(objects[i]) for i, _, _, _ in jobs],
        )
        return {
            i: new
            for (i, _, fit, _), new in zip(jobs, again, strict=True)
            if new.loss < ratio * fit.loss
        }

    def face_hidden_handles(
        self,
        fits: dict[int, tuple[str, ShapeFit]],
        objects: list[ObjectCloud],
        up: np.ndarray,
        refine: FitConfig,
    ) -> dict[int, ShapeFit]:
        """The fits of handled categories (a mug) whose handle is not in view, turned about
        the up axis so that the handle points straight away from the camera (at the cloud
        frame's origin) and refined from there; kept where the objective is under
        ``hidden_handle_ratio`` times the fit's. ``fits``: object index -> (category, fit);
        returns the fits that changed.

        Why: an unseen handle leaves the objective flat over the yaws that hide it, and the
        fit's yaw there is noise; the middle of that range is the least wrong on average. On
        the first 12 rendered mug-on-tree frames (SYNTHETIC) the 6 hidden handles were fitted
        16-134 degrees off (4-39 after this), and a mug hung by a handle that far off falls."""
        ratio = self.naming.hidden_handle_ratio
        if ratio is None:
            return {}
        jobs = []  # (object, category, fit, the fit turned)
        for i, (cat, fit) in fits.items():
            handle = self._handles.get(cat)
            if handle is None or len(handle) == 0:
                continue
            if handle_seen(fit.completed, handle, objects[i].points) >= self.naming.handle_seen_min:
                continue
            centre = fit.pose[:3, 3]
            towards = fit.completed[handle].mean(axis=0) - centre  # the handle's way
            away = centre  # from the camera at the origin
            towards, away = towards - (towards @ up) * up, away - (away @ up) * up
            if np.linalg.norm(towards) < 1e-6 or np.linalg.norm(away) < 1e-6:
                continue
            angle = np.arctan2(up @ np.cross(towards, away), towards @ away)
            jobs.append((i, cat, fit, _turned(fit, up, float(angle))))
        return self._refined_from(jobs, objects, up, refine, ratio)

    def settle_yaw(
        self, category: str, fit: ShapeFit, obj: ObjectCloud, up: np.ndarray, seed: int = 0
    ) -> ShapeFit:
        """One upright fit's yaw as ``shape_many`` settles a named object's: the yaw sweep,
        then an unseen handle turned away from the camera (for a fit made elsewhere, such as a
        demonstration's, to be the shape the predictions see)."""
        if fit.mode != "upright":
            return fit
        refine = replace(self.naming.refine_fit or self.fit_config, mode="upright", seed=seed)
        fit = self.sweep_yaw({0: (category, fit)}, [obj], up, refine).get(0, fit)
        return self.face_hidden_handles({0: (category, fit)}, [obj], up, refine).get(0, fit)

    def shape_many(
        self,
        objects: list[ObjectCloud],
        up: np.ndarray | None = None,
        plane_offset: float | None = None,
        classes: Sequence[str] | None = None,
        seed: int = 0,
    ) -> list[ShapedObject]:
        """Label and fit every object of a frame; the fits of one category run batched."""
        mode: Mode = "upright" if up is not None else "so3"
        full = replace(self.fit_config, mode=mode, seed=seed)
        quick = replace(self.naming.quick_fit, mode=mode, seed=seed)
        refine = replace(self.naming.refine_fit or full, mode=mode, seed=seed)
        again = replace(self.naming.retry_fit or full, mode=mode, seed=seed)
        allowed = (
            [c for c in (self.category_for(x) for x in classes) if c]
            if classes
            else [
                c for c, f in self.fitters.items() if f.model.metadata.get("named_by_default", True)
            ]
        )
        result: dict[int, ShapedObject] = {}
        named: list[tuple[int, str]] = []  # objects whose category the detector gave
        shortlist: list[tuple[int, str]] = []  # (object, candidate) quick fits for the rest
        for i, obj in enumerate(objects):
            if obj.label != "unknown":
                cat = self.category_for(obj.label)
                if cat is None:
                    result[i] = self._unknown(obj, obj.label, up)  # a class we have no model for
                else:
                    named.append((i, cat))
                continue
            size = observed_size(obj.points, up, plane_offset)
            cands = [c for c in dict.fromkeys(allowed) if self.plausible(c, size)]
            if self.naming.shape_cues and up is not None:
                ruled_out = ruled_out_by_shape(obj, up, plane_offset)  # once: normals per call
                cands = [c for c in cands if c not in ruled_out]
            if not cands:  # no category comes in its size: nothing explains it
                result[i] = self._unknown(replace(obj, score=0.0), "unknown", up)
            shortlist += [(i, c) for c in cands]
        quick_fits = self._fit_groups(shortlist, objects, up, quick)
        # the quick fits shortlist; full fits of the finalists decide (measured: quick fits alone
        # confuse a mug with a can on synthetic scenes, full fits do not)
        shortlisted = list(dict.fromkeys(i for i, _ in shortlist))
        finalists: list[tuple[int, str]] = list(named)
        for i in shortlisted:
            quick_m = {c: quick_fits[(i, c)].observed_chamfer_m for j, c in shortlist if j == i}
            picked = finalists_of(quick_m, self.naming)
            # a handled category's twin is refined beside it, for the handle cue to choose
            # between them (a cup's single quick start lags a mug's twelve: 3.2 against 1.5 mm
            # on a rendered cup, 1.6 against 1.5 refined; SYNTHETIC)
            twin = HANDLED.get(picked[0]) if picked else None
            if self.naming.handleless_ratio is not None and twin in quick_m and twin not in picked:
                picked.append(twin)
            finalists += [(i, c) for c in picked]
        # the full fits refine the quick ones (same model, same cloud) instead of searching again
        full_fits = self._fit_groups(finalists, objects, up, full, quick_fits, refine)
        # an object whose best refined fit still explains its cloud poorly searches again with
        # that category before it is called unknown (a quick fit can start in the wrong basin)
        best_refined = {  # (mean distance mm, category) per shortlisted object
            i: min(
                (1000.0 * full_fits[(j, c)].observed_chamfer_m, c) for j, c in finalists if j == i
            )
            for i in shortlisted
        }
        retry = [
            (i, c)
            for i, (mm, c) in best_refined.items()
            if self.naming.retry_poor_fits
            and self.naming.unknown_above_mm < mm <= self.naming.retry_below_mm
        ]
        for key, fit in self._fit_groups(retry, objects, up, again).items():
            if fit.observed_chamfer_m < full_fits[key].observed_chamfer_m:
                full_fits[key] = fit
        # each shortlisted object's best refined fit: (mean distance m, category)
        chosen = {
            i: min((full_fits[(i, c)].observed_chamfer_m, c) for j, c in finalists if j == i)
            for i in shortlisted
        }
        if mode == "upright" and up is not None:
            # the fits a name will carry, their yaw swept before the handle cue reads them
            fitted = {i: (cat, full_fits[(i, cat)]) for i, cat in named}
            fitted.update(  # not those too far off for a turn to rescue (retry_below_mm)
                {
                    i: (c, full_fits[(i, c)])
                    for i, (m, c) in chosen.items()
                    if m * 1000.0 <= self.naming.retry_below_mm
                }
            )
            full_fits.update(
                {
                    (i, fitted[i][0]): fit
                    for i, fit in self.sweep_yaw(fitted, objects, up, refine).items()
                }
            )
        named_as: dict[int, str] = {}  # the category each fitted object is named as
        for i, cat in named:
            result[i] = ShapedObject(objects[i], objects[i].label, full_fits[(i, cat)])
            named_as[i] = cat
        for i in shortlisted:
            best = self._handleless_twin(i, chosen[i][1], objects[i], full_fits)
            best_m = full_fits[(i, best)].observed_chamfer_m
            # named by fitting: the score says how well the model explains the observed points
            scored = replace(objects[i], score=fit_score(best_m))
            if best_m * 1000.0 > self.naming.unknown_above_mm:
                result[i] = self._unknown(scored, "unknown", up)
            else:
                result[i] = ShapedObject(scored, best, full_fits[(i, best)])
                named_as[i] = best
        if mode == "upright" and up is not None:
            # once named (the handleless twin reads where the fit put the handle): an unseen
            # handle turned to where it is likeliest
            handled = {i: (c, full_fits[(i, c)]) for i, c in named_as.items() if c in self._handles}
            for i, fit in self.face_hidden_handles(handled, objects, up, refine).items():
                cloud = result[i].cloud
                if i in shortlisted:  # named by fitting: its score follows the fit it carries
                    cloud = replace(cloud, score=fit_score(fit.observed_chamfer_m))
                result[i] = replace(result[i], cloud=cloud, fit=fit)
        return [result[i] for i in range(len(objects))]

    def _handleless_twin(
        self, i: int, best: str, obj: ObjectCloud, fits: dict[tuple[int, str], ShapeFit]
    ) -> str:
        """``best``, or its handleless twin (evidence.HANDLED: a mug's is the cup) when the
        best fit's handle is not in the cloud (``handle_seen`` under ``handle_seen_min``) but
        behind the body, and the twin's refined fit is within ``handleless_ratio`` of it.

        Why: a mug model explains a cup's cloud as well as a cup model does, its handle put
        where the camera did not look. With whole clouds (clouds.joined_clusters) rendered cups
        seen whole were named mugs (SYNTHETIC, grasp benchmark seeds 0-5: cups named right 28
        of 41 against 33 before); on the fits of those seeds the fitted handle's share near the
        cloud was 0.00-0.08 for the hidden ones and 0.43-0.93 where it was in view."""
        twin = HANDLED.get(best)
        ratio = self.naming.handleless_ratio
        if twin is None or ratio is None or (i, twin) not in fits:
            return best
        handle = self._handles[best]
        seen = handle_seen(fits[(i, best)].completed, handle, obj.points)
        if seen >= self.naming.handle_seen_min:
            return best
        # a handle fitted on the camera's side of the body, where it would be in view, is a
        # poor fit, not a hidden handle: only one behind the body is (the camera at the cloud
        # frame's origin). On a real frame (tabletop_02) a mug's fit had its handle there,
        # unseen, and the cup fitted within 6%.
        if _handle_towards_camera(fits[(i, best)], handle):
            return best
        near = fits[(i, twin)].observed_chamfer_m <= ratio * fits[(i, best)].observed_chamfer_m
        return twin if near else best

    def _unknown(self, obj: ObjectCloud, label: str, up: np.ndarray | None) -> ShapedObject:
        if up is None:
            up = -np.asarray(obj.points.mean(0)) / np.linalg.norm(obj.points.mean(0))
        pose, ext = plane_frame_extents(obj.points, up)
        return ShapedObject(obj, label, None, pose, ext)


def object_result(
    fit: ShapeFit,
    object_id: int = 0,
    label: str | None = None,
    score: float = 1.0,
    box_xyxy: list[float] | None = None,
    num_points: int = 0,
    include_mesh: bool = True,
) -> ObjectResult:
    """An :class:`ObjectResult` from a fitted shape (pose, scale, latent, fit info, mesh)."""
    mesh = None
    if include_mesh:
        mesh = Mesh(vertices=np.round(fit.vertices, 6).tolist(), faces=fit.faces.tolist())
    return ObjectResult(
        id=object_id,
        label=label or fit.model_name,
        score=float(score),
        box_xyxy=box_xyxy,
        num_points=int(num_points),
        pose=Pose.from_matrix(fit.pose),
        scale=fit.scale.tolist(),
        latent=fit.latent.tolist(),
        fit=FitInfo(
            loss=fit.loss,
            model=fit.model_name,
            mode=fit.mode,
            observed_chamfer_mm=fit.observed_chamfer_m * 1000.0,
            seconds=fit.seconds,
        ),
        mesh=mesh,
    )


def shaped_result(obj: ShapedObject, object_id: int, include_mesh: bool = True) -> ObjectResult:
    """The result for a fitted or an unknown object."""
    box = list(obj.cloud.box_xyxy)
    if obj.fit is not None:
        return object_result(
            obj.fit, object_id, obj.label, obj.cloud.score, box, obj.cloud.num_points, include_mesh
        )
    assert obj.box_pose is not None and obj.box_extents is not None
    t0 = time.perf_counter()
    mesh = None
    if include_mesh:
        cube = trimesh.creation.box(extents=obj.box_extents, transform=obj.box_pose)
        mesh = Mesh(vertices=np.round(cube.vertices, 6).tolist(), faces=cube.faces.tolist())
    return ObjectResult(
        id=object_id,
        label=obj.label,
        score=obj.cloud.score,
        box_xyxy=box,
        num_points=obj.cloud.num_points,
        pose=Pose.from_matrix(obj.box_pose),
        scale=obj.box_extents.tolist(),
        latent=[],
        fit=FitInfo(
            loss=0.0,
            model="none",
            mode="box",
            observed_chamfer_mm=0.0,
            seconds=time.perf_counter() - t0,
        ),
        mesh=mesh,
    )
