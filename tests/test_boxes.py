"""models/boxes: the column-by-column box helpers give numpy's own answers."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from warpgrasp.models.boxes import bounds, inside


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 500), st.floats(-0.5, 0.5))
def test_bounds_and_inside_are_numpys(seed, count, shift):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(count, 3)) + shift
    lo, hi = bounds(points)
    assert np.array_equal(lo, points.min(0)) and np.array_equal(hi, points.max(0))
    cells = np.floor(points * 10).astype(np.int64)  # integer arrays too
    assert np.array_equal(bounds(cells)[1], cells.max(0))
    # on a coarse grid many points lie on the box's faces, which count as inside
    grid = np.round(points * 2) / 2
    box_lo, box_hi = np.sort(np.round(rng.normal(size=(2, 3)) * 2) / 2, axis=0)
    want = ((grid >= box_lo) & (grid <= box_hi)).all(axis=1)
    assert np.array_equal(inside(grid, box_lo, box_hi), want)
