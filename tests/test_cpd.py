"""Our CPD agrees with pycpd (a library implementation) and its field extends consistently."""

from __future__ import annotations

import numpy as np
import pytest

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.cpd import CPDSource, register_nonrigid
from warpgrasp.models.shape.learning import sample_surface


@pytest.fixture(scope="module")
def clouds() -> tuple[np.ndarray, np.ndarray]:
    a = sample_surface(procedural.generate("mug", 0), 300, seed=0)
    b = sample_surface(procedural.generate("mug", 1), 300, seed=1)
    return a, b


@pytest.mark.slow
@pytest.mark.parametrize("beta", [0.03, 0.5])
def test_full_rank_matches_pycpd(clouds, beta: float) -> None:
    pycpd = pytest.importorskip("pycpd")
    src, tgt = clouds
    ref = pycpd.DeformableRegistration(
        X=tgt, Y=src, alpha=0.01, beta=beta, max_iterations=60, tolerance=0.0
    )
    ref_warped, _ = ref.register()
    ours = register_nonrigid(
        src, tgt, alpha=0.01, beta=beta, max_iterations=60, tolerance=0.0, rank=None
    )
    assert np.abs(ours.warped - ref_warped).max() < 1e-5  # metres: agreement to 10 µm
    assert ours.sigma2 == pytest.approx(ref.sigma2, rel=1e-4)


def test_low_rank_is_close_to_full_rank_and_improves_the_fit(clouds) -> None:
    src, tgt = clouds
    full = register_nonrigid(src, tgt, beta=0.05, rank=None, max_iterations=60)
    low = register_nonrigid(src, tgt, beta=0.05, rank=150, max_iterations=60)
    from scipy.spatial import cKDTree

    before = cKDTree(src).query(tgt)[0].mean()
    after = cKDTree(low.warped).query(tgt)[0].mean()
    after_full = cKDTree(full.warped).query(tgt)[0].mean()
    assert after < 0.6 * before  # 300-point clouds: about 3 mm is their own sampling spacing
    # the rank-150 kernel explains the target nearly as well as the full one
    assert after < after_full + 1.0e-3


def test_field_extends_to_new_points_consistently(clouds) -> None:
    src, tgt = clouds
    source = CPDSource.prepare(src, beta=0.05, rank=100)
    res = register_nonrigid(source, tgt, beta=0.05, max_iterations=40)
    # evaluated at the source points themselves, the extension reproduces the warp
    np.testing.assert_allclose(src + res.displacement_at(src), res.warped, atol=1e-6)
    # and it is smooth: nearby points move alike
    moved = res.displacement_at(src + 1e-4)
    assert np.abs(moved - res.displacement_at(src)).max() < 1e-3


def test_bad_outlier_weight() -> None:
    with pytest.raises(ValueError, match="outlier weight"):
        register_nonrigid(np.zeros((5, 3)), np.ones((5, 3)), w=1.0)
