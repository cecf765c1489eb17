"""Warp inference fits known instances back, is deterministic, and rejects bad clouds."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import (
    FitConfig,
    ShapeFitter,
    fit_batch,
    fit_shape,
    nearest_indices,
    observed_distances,
)
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.shape.rotations import axis_angle, random_rotations
from warpgrasp.models.zoo import load_model


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    return 500.0 * (cKDTree(a).query(b)[0].mean() + cKDTree(b).query(a)[0].mean())


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


@pytest.fixture(scope="module")
def mug_model():
    return load_model("mug")


def known_instance(model, rng: np.random.Generator, rotation: np.ndarray):
    """A mesh of the model at a known latent, moved by a known pose, and its truth."""
    latent = rng.normal(size=model.num_components) * np.sqrt(model.explained_variance) * 0.8
    verts, faces = model.instance_mesh(latent)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = [0.1, -0.05, 0.6]
    truth = (model.instance_points(latent) @ rotation.T) + pose[:3, 3]
    mesh.apply_transform(pose)
    return mesh, pose, truth


@pytest.mark.parametrize("mode", ["upright", "so3"])
def test_the_objectives_gradient_is_autograds(mug_model, mode: str) -> None:
    """The fit steps on a hand-written gradient of its objective with respect to the model
    points: it must equal autograd's through the same terms (nearest-point fit, size, the
    latent prior) and, through the whole parameter chain, the parameters' gradients (both
    rotation parametrisations: yaw and tilt, and the 6D one of SO(3))."""
    import torch

    from warpgrasp.models.shape import inference

    rng = np.random.default_rng(3)
    cloud = procedural.partial_view(procedural.generate("mug", 10_001), 600, rng)
    cloud = cloud - cloud.mean(0)
    fitter = ShapeFitter(mug_model)
    cfg = FitConfig(mode=mode, starts=12)  # type: ignore[arg-type]
    params, fixed = fitter._init_starts(cloud, np.array([0.0, 0.0, 1.0]), rng, cfg, 8)
    with torch.no_grad():  # starts away from zero, so that every term pulls
        gen = torch.Generator().manual_seed(0)
        for key in ("theta", "tilt", "r6"):
            if key in params:
                params[key].add_(0.1 * torch.randn(params[key].shape, generator=gen))
        params["z"].normal_(0.0, 1.0, generator=gen)
        params["scale"].uniform_(0.8, 1.2, generator=gen)
        params["t"].normal_(0.0, 0.01, generator=gen)
    n = len(fixed)
    obs = inference._tensor(cloud[rng.choice(len(cloud), 250, replace=False)])  # K != M
    st = inference._Starts(
        params,
        fixed,
        torch.zeros(n, dtype=torch.long),
        torch.zeros(n, dtype=torch.long),
        obs[None].expand(n, -1, -1),
    )
    stack = inference._ModelStack([fitter])
    idx = stack.subsample([np.random.default_rng(1)], 300)
    loss = inference._loss(stack, st, idx, cfg)  # the hand-written gradient, into .grad
    mine = {k: v.grad.clone() for k, v in st.params.items()}
    for v in st.params.values():
        v.grad = None
    # autograd through the plain objective and the plain pose and shape, same nearest points
    i = idx[0]
    shape = fitter._canon[i] + (
        (st.params["z"] * fitter._std) @ fitter._comp_rows[i].reshape(-1, 8).T
    ).reshape(n, -1, 3)
    rot = inference._rotation(st, cfg)
    x = (shape * st.params["scale"][:, None]) @ rot.transpose(1, 2) + st.params["t"][:, None]
    torch.testing.assert_close(x.detach(), stack.points(st, idx, cfg).x)
    nn = inference.nearest_indices(st.obs, x.detach())
    matched = torch.gather(x, 1, nn[..., None].expand(-1, -1, 3))
    plain = (
        (matched - st.obs).square().sum(-1).mean(-1)
        + cfg.size_weight * x.square().sum(-1).amax(-1)
        + cfg.latent_prior * st.params["z"].square().mean(-1)
    )
    torch.testing.assert_close(loss, plain.detach())
    plain.sum().backward()
    for k, v in st.params.items():
        assert float(v.grad.abs().max()) > 0.0, k
        torch.testing.assert_close(mine[k], v.grad, rtol=1e-4, atol=1e-7)
    # the free-space term adds its weight times the mean reach's derivative: in a translation,
    # the central difference of that mean (float64 penalty, the points moved as one)
    from warpgrasp.models.shape.free_space import FreeSpace, FreeSpaceBatch

    # a smooth distance image: a point that float32 puts in the next pixel's cell (the fit's
    # rounding against the check's float64) then changes its slope a little, not at random
    i, j = np.mgrid[0:160, 0:200]
    dist = (20.0 + 15.0 * np.sin(i / 7.0) * np.cos(j / 9.0)).astype(np.float32)
    free = FreeSpace(dist, 220, 160, 600.0, 600.0, 320.0, 240.0, 640, 480)
    centre = torch.tensor([[0.0, 0.0, 0.7]])
    for v in st.params.values():
        v.grad = None
    inference._loss(stack, st, idx, cfg, FreeSpaceBatch([free]), centre)
    added = st.params["t"].grad - mine["t"]  # (S, 3)
    x64 = stack.points(st, idx, cfg).x.double() + centre.double()
    batch64 = FreeSpaceBatch([free], torch.float64)
    numeric = torch.zeros(n, 3, dtype=torch.float64)
    for axis in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[axis] = 1e-10  # far from a cell's edge: kinks there
        ahead = batch64.penalty(x64 + step, st.owner).mean(-1)
        behind = batch64.penalty(x64 - step, st.owner).mean(-1)
        numeric[:, axis] = cfg.free_space_weight * (ahead - behind) / 2e-10
    assert float(numeric.abs().max()) > 1e-4  # the model points do reach into it
    torch.testing.assert_close(added.double(), numeric, rtol=5e-5, atol=1e-7)  # measured 1.8e-5


@pytest.mark.parametrize(
    "s, k, m",
    [(3, 7, 5), (40, 300, 300), (2, 1200, 2000), (1, 64, 1)],
    ids=["tiny", "many-batches-per-chunk", "rows-per-chunk", "one-point"],
)
def test_nearest_indices_finds_the_nearest_point(s: int, k: int, m: int) -> None:
    """Both chunkings (one batch's K x M above NN_CHUNK or not) give, per observed point, a model point as near as the true nearest
    (near-ties may pick another point, as near to 1.2e-4 of the distance at 2,000 points)."""
    import torch

    from warpgrasp.models.shape.inference import NN_CHUNK

    assert (k * m > NN_CHUNK) == (k == 1200)  # each chunking is exercised
    gen = torch.Generator().manual_seed(k * m)
    obs = 0.1 * torch.randn(s, k, 3, generator=gen)
    x = 0.1 * torch.randn(s, m, 3, generator=gen)
    x[:, 0] = obs[:, 0]  # an exact hit: squared distance 0 must not go negative
    idx = nearest_indices(obs, x)
    assert idx.shape == (s, k) and idx.dtype == torch.long
    got = (torch.gather(x, 1, idx[..., None].expand(-1, -1, 3)) - obs).norm(dim=-1)
    best = torch.cdist(obs.double(), x.double()).amin(-1)
    assert torch.allclose(got.double(), best, rtol=2e-4, atol=1e-7)
    assert (idx[:, 0] == 0).all() or m == 1


@pytest.mark.parametrize("count", [1, 7])
def test_observed_distances_are_exact_in_order(count: int) -> None:
    """Threaded or not, each pair gets its own observed points' exact distances to its own
    model points, in the order asked (pairs of different sizes, so a mix-up would show)."""
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(count)
    pairs = [
        (rng.normal(size=(50 + 30 * i, 3)), rng.normal(size=(20 + 7 * i, 3))) for i in range(count)
    ]
    got = observed_distances(pairs)
    assert len(got) == count
    for (model, observed), d in zip(pairs, got, strict=True):
        assert d.shape == (len(observed),)
        np.testing.assert_allclose(d, cdist(observed, model).min(1), rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["upright", "so3"])
def test_known_instance_is_fitted_back(mug_model, mode: str) -> None:
    rng = np.random.default_rng(7)
    rot = axis_angle([0, 0, 1], 2.0) if mode == "upright" else random_rotations(1, rng)[0]
    mesh, pose, truth = known_instance(mug_model, rng, rot)
    up = rot @ np.array([0.0, 0.0, 1.0])
    cloud = sample_surface(mesh, 2000, seed=3) + rng.normal(scale=0.0005, size=(2000, 3))
    fit = ShapeFitter(mug_model, FitConfig(mode=mode)).fit(cloud, up=up)
    # limits at 2-3x what was measured here (upright / so3): Chamfer 1.26 / 1.44 mm, rotation
    # 0.16 / 1.59 deg, translation 1.5 / 1.3 mm, scale off by 0.026 / 0.080, observed Chamfer
    # 1.37 / 1.55 mm (other seeds: rotation up to 2.1 deg, translation up to 5.3 mm)
    assert chamfer_mm(fit.completed, truth) < 3.0
    # the handle breaks the mug's symmetry, so the pose itself must come back
    assert rotation_error_deg(fit.pose[:3, :3], pose[:3, :3]) < (0.5 if mode == "upright" else 4.0)
    assert np.linalg.norm(fit.pose[:3, 3] - pose[:3, 3]) < 0.0035
    # scale and latent can trade size a little; the shape itself is checked by the Chamfer above
    np.testing.assert_allclose(fit.scale, 1.0, atol=0.06 if mode == "upright" else 0.2)
    assert fit.observed_chamfer_m < 0.003
    assert fit.vertices.shape == (mug_model.num_vertices, 3)


@pytest.mark.slow
def test_partial_view_of_held_out_mug_is_completed(mug_model) -> None:
    rng = np.random.default_rng(11)
    mesh = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 5)
    full = sample_surface(mesh, 5000, seed=0)
    cloud = procedural.partial_view(mesh, 2000, rng, view_dir=[0.4, 0.7, -0.6])
    fit = fit_shape(mug_model, cloud, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    partial_alone = chamfer_mm(cloud, full)
    assert chamfer_mm(fit.completed, full) < min(5.0, partial_alone)
    np.testing.assert_allclose(fit.extents, mesh.extents, atol=0.015)


@pytest.mark.slow
@pytest.mark.parametrize(("category", "seed"), [("can", 0), ("can", 2), ("cup", 0), ("cup", 2)])
def test_a_round_objects_unseen_depth_is_its_width(category: str, seed: int) -> None:
    """A can or cup seen from one side: its far half is unseen, and a fit free to scale the
    depth apart from the width made it an ellipse (here 3-5 mm short along the view; 1.3-8.6:1
    on real frames). Round categories tie the two horizontal scales."""
    model = load_model(category)
    assert model.metadata["round_section"]
    mesh = procedural.generate(category, procedural.HELD_OUT_SEED_START + seed)
    rng = np.random.default_rng(seed)
    cloud = procedural.partial_view(mesh, 2000, rng, view_dir=[0.0, 1.0, -0.35])
    cloud += rng.normal(scale=0.001, size=cloud.shape)
    fit = ShapeFitter(model, FitConfig(mode="upright")).fit(cloud, up=np.array([0.0, 0.0, 1.0]))
    assert fit.scale[0] == fit.scale[1]
    depth = np.ptp(fit.completed[:, 1])  # along the view's horizontal part
    # measured 0-1 mm off tied, 3-5 mm with the scales free
    assert abs(depth - mesh.extents[1]) < 0.0025


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["upright", "so3"])
def test_refining_a_quick_fit_keeps_its_pose_and_improves_it(mug_model, mode: str) -> None:
    from warpgrasp.pipelines.shape import QUICK_FIT

    rng = np.random.default_rng(3)
    rot = axis_angle([0, 0, 1], -1.2) if mode == "upright" else random_rotations(1, rng)[0]
    mesh, pose, truth = known_instance(mug_model, rng, rot)
    up = rot @ np.array([0.0, 0.0, 1.0])
    cloud = sample_surface(mesh, 2000, seed=5) + rng.normal(scale=0.0005, size=(2000, 3))
    fitter = ShapeFitter(mug_model, FitConfig(mode=mode))
    quick = fitter.fit_many([cloud], up, replace(QUICK_FIT, mode=mode))[0]
    refined = fitter.fit_many([cloud], up, init=[quick])[0]
    assert refined.loss <= quick.loss * 1.05
    assert chamfer_mm(refined.completed, truth) < 3.0
    assert rotation_error_deg(refined.pose[:3, :3], quick.pose[:3, :3]) < 10.0  # no new search
    assert rotation_error_deg(refined.pose[:3, :3], pose[:3, :3]) < 10.0
    with pytest.raises(ValueError, match="init has 1 fits for 2 clouds"):
        fitter.fit_many([cloud, cloud], up, init=[quick])


@pytest.mark.slow
def test_fit_is_deterministic_per_seed(mug_model) -> None:
    rng = np.random.default_rng(2)
    cloud = procedural.partial_view(procedural.generate("mug", 10_001), 800, rng)
    a = fit_shape(mug_model, cloud, seed=4, mode="so3")
    b = fit_shape(mug_model, cloud, seed=4, mode="so3")
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.latent, b.latent)


@pytest.mark.slow
def test_one_batch_over_several_models_fits_each_pair_as_alone() -> None:
    """Naming fits every plausible category to every object in one optimisation; each pair
    comes out as it would alone (per-pair seeds, per-model subsamples). Not to the bit: BLAS
    sums a batch's gradients in an order that depends on the batch size, and float32 descent
    turns 1e-9 into millimetres of a quick fit's pose, so the test allows optimisation noise, far below
    what a pair given the wrong model or cloud would show."""
    from warpgrasp.pipelines.shape import QUICK_FIT

    rng = np.random.default_rng(7)
    up = np.array([0.0, 0.0, 1.0])
    mug, can = ShapeFitter(load_model("mug")), ShapeFitter(load_model("can"))
    clouds = [
        procedural.partial_view(procedural.generate(c, 10_003), 700, rng) for c in ("mug", "can")
    ]
    cfg = replace(QUICK_FIT, mode="upright")
    pairs = [(mug, clouds[0]), (can, clouds[0]), (can, clouds[1]), (mug, clouds[1])]
    together = fit_batch([f for f, _ in pairs], [c for _, c in pairs], up, cfg)
    for k, ((fitter, cloud), fit) in enumerate(zip(pairs, together, strict=True)):
        alone = fitter.fit(cloud, up, cfg)
        assert fit.model_name == fitter.model.category
        if k in (0, 2):  # the right model: measured 0.5 and 0.0 mm apart
            assert np.linalg.norm(fit.pose[:3, 3] - alone.pose[:3, 3]) < 0.005
            assert rotation_error_deg(fit.pose[:3, :3], alone.pose[:3, :3]) < 3.0
        # a wrong model's fit lies in a flat valley: on one machine the can on the mug's
        # cloud ended 5.8 mm from its fit alone with the objective within 0.01 mm of it
        # measured: within 0.2 mm; the wrong model on a cloud is 1.4 mm worse
        assert abs(fit.observed_chamfer_m - alone.observed_chamfer_m) < 0.0005
    # the mug's own model explains the mug better than the can's does, and the can's the can
    assert together[0].observed_chamfer_m < together[1].observed_chamfer_m
    assert together[2].observed_chamfer_m < together[3].observed_chamfer_m
    with pytest.raises(ValueError, match="1 fitters for 2 clouds"):
        fit_batch([mug], clouds, up, cfg)


@pytest.mark.slow
def test_a_category_far_behind_its_rivals_stops_early_and_the_winner_is_unchanged() -> None:
    """Naming races the categories tried on one object: a pair far behind its cloud's best at a
    halving stops there with its fit so far (a one-start pair from the second halving on); the
    other pairs run on as without the race."""
    from warpgrasp.pipelines.shape import QUICK_FIT

    rng = np.random.default_rng(11)
    up = np.array([0.0, 0.0, 1.0])
    mug, plate = ShapeFitter(load_model("mug")), ShapeFitter(load_model("plate"))
    cloud = procedural.partial_view(procedural.generate("mug", 10_004), 700, rng)
    cfg = replace(QUICK_FIT, mode="upright")
    assert cfg.race_ratio is not None
    total = cfg.coarse_steps + cfg.fine_steps
    raced = fit_batch([mug, plate], [cloud, cloud], up, cfg, rivals=[0, 0])
    free = fit_batch([mug, plate], [cloud, cloud], up, replace(cfg, race_ratio=None))
    assert [f.steps for f in free] == [total, total]
    assert raced[0].steps == total and raced[1].steps < total  # the plate lost, early
    # ... but not before the second halving (step 20 of 40): one start, as a yaw-symmetric
    # model has, has no other to fall back on while it converges (a real cup's stopped at
    # step 10 at 10 mm, where it ends at 2.0, its cloud's best)
    assert raced[1].steps == 20
    assert raced[1].observed_chamfer_m > 2.0 * raced[0].observed_chamfer_m
    assert np.linalg.norm(raced[0].pose[:3, 3] - free[0].pose[:3, 3]) < 0.005
    assert rotation_error_deg(raced[0].pose[:3, :3], free[0].pose[:3, :3]) < 3.0
    assert abs(raced[0].observed_chamfer_m - free[0].observed_chamfer_m) < 0.0005
    # pairs on different clouds are not rivals
    apart = fit_batch([mug, plate], [cloud, cloud], up, cfg, rivals=[0, 1])
    assert [f.steps for f in apart] == [total, total]
    with pytest.raises(ValueError, match="rivals has 1 entries for 2 clouds"):
        fit_batch([mug, plate], [cloud, cloud], up, cfg, rivals=[0])
    with pytest.raises(ValueError, match="race_ratio must be above 1"):
        fit_batch([mug], [cloud], up, replace(cfg, race_ratio=1.0), rivals=[0])


def _model_tilt_deg(fit, up: np.ndarray) -> float:
    model_up_in_cloud = fit.pose[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(model_up_in_cloud @ up, -1, 1))))


@pytest.mark.parametrize(
    ("mode", "limit_true", "limit_flipped"),
    [
        # measured: tilt 3.8 deg from the true up; 92.7 deg from a flipped one (the starts are
        # in the upper hemisphere, the descent drifts a few degrees past it); so3: 179.5
        ("hemisphere", 10.0, 100.0),
        # measured 1.0 and 8.8 deg; the flipped case is held by the tilt bound itself
        # (10 deg about x then y: at most 14.1 deg)
        ("upright", 3.0, 14.2),
    ],
)
@pytest.mark.slow
def test_up_constrained_modes_keep_the_model_upright(
    mug_model, mode: str, limit_true: float, limit_flipped: float
) -> None:
    """Given the true up, the fit is upright; given the opposite up, the constraint binds and
    the model is kept (nearly) upright about that one, where an unconstrained fit turns it
    over (so3: 179.5 deg from the flipped up), so a mode that ignored ``up`` would fail."""
    from warpgrasp.models.shape.rotations import align_vectors

    rng = np.random.default_rng(5)
    up = np.array([0.0, -0.6, -0.8])  # a camera looking down at a table: up is -y, -z-ish
    mesh = procedural.generate("mug", 10_002)
    align = np.eye(4)
    align[:3, :3] = align_vectors([0, 0, 1], up)
    mesh.apply_transform(align)
    cloud = procedural.partial_view(mesh, 1500, rng)
    assert _model_tilt_deg(fit_shape(mug_model, cloud, up=up, mode=mode), up) < limit_true
    flipped = fit_shape(mug_model, cloud, up=-up, mode=mode)
    assert _model_tilt_deg(flipped, -up) < limit_flipped


@pytest.mark.parametrize(
    ("cloud", "kwargs", "message"),
    [
        (np.zeros((100, 2)), {}, r"must be \(N, 3\)"),
        (np.full((50, 3), np.nan), {}, "finite points"),
        (np.random.default_rng(0).normal(size=(5, 3)), {}, "at least 10"),
        (
            np.random.default_rng(0).normal(size=(100, 3)) * 0.05,
            {"mode": "upright"},
            "up direction",
        ),
        (
            np.random.default_rng(0).normal(size=(100, 3)) * 0.05,
            {"mode": "sideways"},
            "mode must be",
        ),
    ],
)
def test_bad_clouds_are_rejected(mug_model, cloud, kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        fit_shape(mug_model, cloud, **kwargs)


# the real segmented clouds of a UR5 setup (table frame, z up): (scene, key, category, mode);
# the mugs hang on a tree by their handles, so they are not upright
REAL = [
    ("mug_tree_0", "mug", "mug", "so3"),
    ("mug_tree_1", "mug", "mug", "so3"),
    ("bowl_on_mug_0", "bowl", "bowl", "upright"),
    ("bowl_on_mug_1", "bowl", "bowl", "upright"),
    ("bottle_in_box_0", "bottle", "bottle", "upright"),
    ("bottle_in_box_1", "box", "open_box", "upright"),  # the box the bottle stands in: open-topped
]
# mean observed-to-surface distance allowed, mm. The open box is seen past the bottle standing
# in it: its fits land at 2.86-3.11 mm over seeds 0-3 (float64 and float32 fits alike), so 3 mm
# would be a coin toss for it.
TOLERANCE_MM = {"bottle_in_box_1": 3.5}


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.parametrize(("scene", "key", "category", "mode"), REAL)
def test_real_clouds_are_explained(
    shared_data: Path, scene: str, key: str, category: str, mode: str
) -> None:
    with np.load(shared_data / "clouds" / f"{scene}.npz") as data:
        cloud = data[key].astype(np.float64)
    fit = fit_shape(load_model(category), cloud, up=np.array([0.0, 0.0, 1.0]), mode=mode)
    # one-sided Chamfer, observed points -> the completed object's surface (its mesh)
    surface = trimesh.Trimesh(fit.vertices, fit.faces, process=False)
    d = trimesh.proximity.closest_point(surface, cloud)[1]
    assert d.mean() * 1000.0 < TOLERANCE_MM.get(scene, 3.0)
    obs_extent = np.percentile(cloud, 98, axis=0) - np.percentile(
        cloud, 2, axis=0
    )  # robust to strays
    completed_extent = fit.completed.max(0) - fit.completed.min(0)
    # plausible: about as big as what was seen (minus noise), not absurdly bigger
    assert np.all(completed_extent > obs_extent * 0.8 - 0.005)
    assert np.all(completed_extent < obs_extent * 2.0 + 0.03)


@pytest.mark.slow
def test_the_naming_refinement_does_not_undo_a_good_quick_fit() -> None:
    """The finalists' refinement starts from the quick fit with fresh Adam moments, whose first
    steps move every parameter by about the learning rate: at the search's rate it kicked
    converged bottles to 4-10 mm (seeds 0 and 2 here). It must end no worse than it started."""
    from warpgrasp.pipelines.perception import Perception
    from warpgrasp.pipelines.shape import QUICK_FIT, REFINE_FIT
    from warpgrasp.synthetic import tabletop_scene

    bottle = ShapeFitter(load_model("bottle"))
    for seed in range(4):
        seen = Perception()(tabletop_scene(["bottle"], seed=seed, distance=0.7).frame)
        (obj,) = seen.objects
        up = seen.plane.normal
        quick = fit_batch(
            [bottle], [obj.points], up, replace(QUICK_FIT, mode="upright"), None, [obj.free_space]
        )[0]
        refined = fit_batch([bottle], [obj.points], up, REFINE_FIT, [quick], [obj.free_space])[0]
        assert refined.observed_chamfer_m < quick.observed_chamfer_m + 0.0003, seed
        assert refined.observed_chamfer_m < 0.003, seed


def test_a_fits_distance_on_a_subsample_estimates_the_whole_clouds() -> None:
    """``final_observed_points`` measures a finished fit on a fixed subsample of its cloud:
    the same optimisation, the same start chosen, and a mean distance close to the one over
    every point (measured 0.004-0.046 mm apart on these views; asserted under 0.15 mm)."""
    model = load_model("mug")
    quick = FitConfig(mode="upright", starts=6, coarse_steps=15, fine_steps=5)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        cloud = procedural.partial_view(procedural.generate("mug", 20 + seed), 4000, rng)
        up = np.array([0.0, 0.0, 1.0])
        whole = fit_batch([ShapeFitter(model)], [cloud], up, quick)[0]
        sub = fit_batch(
            [ShapeFitter(model)], [cloud], up, replace(quick, final_observed_points=1000)
        )[0]
        np.testing.assert_array_equal(sub.latent, whole.latent)
        assert abs(sub.observed_chamfer_m - whole.observed_chamfer_m) * 1000 < 0.15
        # on exactly 1,000 of the cloud's points, not the whole cloud's
        truth = cKDTree(sub.completed).query(cloud)[0]
        assert sub.observed_chamfer_m != pytest.approx(float(truth.mean()), abs=1e-9)
