"""Warp learning on a small generated set gives a model that reconstructs held-out instances."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import fit_shape
from warpgrasp.models.shape.learning import (
    LearnConfig,
    learn_shape_model,
    sample_surface,
    select_canonical,
    subdivide_long_edges,
)

FAST = LearnConfig(
    num_components=4,
    cloud_points=600,
    canonical_samples=1500,
    cpd_points=500,
    selection_points=200,
    cpd_iterations=60,
)


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    return 500.0 * (cKDTree(a).query(b)[0].mean() + cKDTree(b).query(a)[0].mean())


@pytest.fixture(scope="module")
def cup_model():
    meshes = [procedural.generate("cup", s) for s in range(6)]
    return learn_shape_model(meshes, "cup", FAST)


@pytest.mark.slow
def test_learned_model_layout(cup_model) -> None:
    m = cup_model
    assert m.num_components == 4
    idx = m.metadata["canonical_index"]
    canon_mesh = subdivide_long_edges(procedural.generate("cup", idx), FAST.max_edge_fraction)
    assert m.num_vertices == len(canon_mesh.vertices)
    np.testing.assert_allclose(m.canonical_points[: m.num_vertices], canon_mesh.vertices)
    assert m.num_points == m.num_vertices + FAST.canonical_samples
    assert np.all(np.diff(m.explained_variance) <= 1e-12)  # sorted, largest first


@pytest.mark.slow
def test_learned_model_reconstructs_a_held_out_instance(cup_model) -> None:
    held_out = procedural.generate("cup", procedural.HELD_OUT_SEED_START)
    full = sample_surface(held_out, 3000, seed=0)
    fit = fit_shape(cup_model, full, up=np.array([0.0, 0.0, 1.0]), mode="upright")
    mean_shape = cup_model.instance_points()
    # the learned shape space explains the new cup far better than the canonical shape does.
    # Measured over seeds 0-3: 2.38-2.51 mm from the one yaw start a round model gets, 2.34-2.39
    # from 12 yaw starts (the best of many near-equal minima); the canonical shape is over 4 mm
    assert chamfer_mm(fit.completed, full) < 2.6
    assert chamfer_mm(fit.completed, full) < 0.6 * chamfer_mm(mean_shape, full)


@pytest.mark.slow
def test_canonical_selection() -> None:
    # three near-identical cups and one large bowl
    clouds = [sample_surface(procedural.generate("cup", s), 300, seed=s) for s in range(3)]
    clouds.append(sample_surface(procedural.generate("bowl", 0), 300, seed=9))
    idx, raw = select_canonical(clouds, "approx", FAST)
    assert idx != 3  # raw Chamfer: the odd one out is never the canonical
    off = ~np.eye(4, dtype=bool)
    assert np.all(np.diag(raw) == 0) and np.all(raw[off] > 0)
    idx_w, warped = select_canonical(clouds, "exhaustive", FAST)
    assert 0 <= idx_w < 4
    # warping a source onto a target explains the target better than the raw source did
    assert np.all(warped[off] < raw[off])
    assert select_canonical(clouds, "2", FAST)[0] == 2
    with pytest.raises(ValueError, match="out of range"):
        select_canonical(clouds, "7", FAST)


def test_learning_rejects_too_few_meshes_or_components() -> None:
    meshes = [procedural.generate("cup", s) for s in range(2)]
    with pytest.raises(ValueError, match="num_components"):
        learn_shape_model(meshes, "cup", FAST)
    with pytest.raises(ValueError, match="at least 2"):
        learn_shape_model(meshes[:1], "cup", FAST)


@pytest.mark.parametrize("shape", [(12, 300), (5, 40), (30, 6)])
def test_principal_components_are_what_scikit_learn_finds(shape) -> None:
    """The reference: scikit-learn's exact PCA (a dev dependency only)."""
    sklearn = pytest.importorskip("sklearn.decomposition", reason="part of the dev extra")
    from warpgrasp.models.shape.learning import principal_components

    rng = np.random.default_rng(shape[0])
    x = rng.normal(size=shape) * np.linspace(3.0, 0.1, shape[1]) + rng.normal(size=shape[1])
    n = min(shape) - 1
    ref = sklearn.PCA(n_components=n, svd_solver="full").fit(x)
    mean, comps, var = principal_components(x, n)
    np.testing.assert_allclose(mean, ref.mean_, atol=1e-12)
    np.testing.assert_allclose(var, ref.explained_variance_, rtol=1e-10)
    np.testing.assert_allclose(comps, ref.components_, atol=1e-9)
    with pytest.raises(ValueError, match="principal_components"):
        principal_components(x, min(shape) + 1)
