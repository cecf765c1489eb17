"""A category's mean shape standing in for a fit, for the placement tests: the placement code
reads a fit's pose, mode, completed points and mesh only."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from warpgrasp.models.zoo import load_model


def canonical_fit(category: str, pose: np.ndarray) -> SimpleNamespace:
    """A category's mean shape as a fit at ``pose`` (no warp: the fit of its own canonical)."""
    model = load_model(category)
    verts, faces = model.instance_mesh()
    moved = lambda p: p @ pose[:3, :3].T + pose[:3, 3]  # noqa: E731
    return SimpleNamespace(
        pose=pose, mode="upright", completed=moved(model.instance_points()),
        vertices=moved(verts), faces=faces,
    )  # fmt: skip
