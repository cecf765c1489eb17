"""Rotation helpers: what each promises, checked on many draws (scipy does the arithmetic;
these pin the contracts the fits rely on: shortest alignment, draw order, the start set)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from warpgrasp.models.shape.rotations import (
    align_vectors,
    axis_angle,
    gram_schmidt,
    matrix_to_quaternion_xyzw,
    octahedral_group,
    random_rotations,
)


def is_rotation(r: np.ndarray) -> bool:
    return bool(np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1))


@pytest.mark.parametrize("seed", range(20))
def test_align_vectors_is_the_shortest_turn_from_a_to_b(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=3), rng.normal(size=3) * 3
    r = align_vectors(a, b)
    ua, ub = a / np.linalg.norm(a), b / np.linalg.norm(b)
    assert is_rotation(r)
    np.testing.assert_allclose(r @ ua, ub, atol=1e-9)
    turned = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert turned == pytest.approx(np.degrees(np.arccos(ua @ ub)), abs=1e-6)  # no extra spin


@pytest.mark.parametrize("a", [[0, 0, 1], [1, 0, 0], [0.3, -0.2, 0.9]])
def test_align_vectors_of_equal_and_opposite_directions(a) -> None:
    a = np.asarray(a, float)
    np.testing.assert_allclose(align_vectors(a, 2 * a), np.eye(3), atol=1e-12)
    r = align_vectors(a, -a)
    assert is_rotation(r)
    np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), -a / np.linalg.norm(a), atol=1e-9)


def test_axis_angle_turns_about_its_axis_by_its_angle() -> None:
    r = axis_angle([0, 0, 2], np.pi / 2)  # the axis need not be unit length
    np.testing.assert_allclose(r @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    axis = np.array([1.0, 2.0, -1.0])
    r = axis_angle(axis, 1.1)
    np.testing.assert_allclose(r @ axis, axis, atol=1e-12)
    np.testing.assert_allclose(
        axis_angle(axis, 1.1) @ axis_angle(axis, -1.1), np.eye(3), atol=1e-12
    )


def test_random_rotations_are_proper_uniform_and_drawn_in_a_fixed_order() -> None:
    rs = random_rotations(4000, np.random.default_rng(0))
    assert rs.shape == (4000, 3, 3) and all(is_rotation(r) for r in rs[:50])
    # uniform on SO(3): every entry averages 0 (standard error about 0.009 here)
    assert np.abs(rs.mean(0)).max() < 0.03
    # the first ones are the first draws: a longer batch starts with a shorter one
    np.testing.assert_allclose(random_rotations(5, np.random.default_rng(0)), rs[:5], atol=1e-12)


def test_octahedral_group_is_the_24_axis_permutations_in_a_fixed_order() -> None:
    g = octahedral_group()
    assert g.shape == (24, 3, 3) and all(is_rotation(r) for r in g)
    assert len({tuple(r.ravel()) for r in g}) == 24
    np.testing.assert_array_equal(g[0], np.eye(3))  # the so3 fit's first start: no turn


def test_gram_schmidt_gives_rotations_and_quaternions_have_w_up() -> None:
    r6 = torch.randn(100, 2, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rs = gram_schmidt(r6).numpy()
    assert all(is_rotation(r) for r in rs)
    for r in rs[:20]:
        q = matrix_to_quaternion_xyzw(r)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
