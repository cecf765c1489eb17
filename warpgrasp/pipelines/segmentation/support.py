"""The work surface: the support plane, how high every pixel stands above it, which pixels
lie over the table (objects may stand there) and which are the table itself."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tabletop import (
    SupportPlane,
    TabletopConfig,
    find_support_plane,
    height_noise_floor,
    over_grids,
    plane_basis,
    table_region,
)


@dataclass
class WorkSurface:
    plane: SupportPlane
    height: np.ndarray  # (H, W) metres above the plane, NaN where depth is missing
    planar: np.ndarray  # (H, W, 2) metres along the table, NaN where depth is missing
    over_table: np.ndarray  # (H, W) bool: above the plane and over the table's extent
    near_table: np.ndarray  # (H, W) bool: over the table or within an object's reach of it
    noise_floor: np.ndarray  # (H, W) metres: heights below this are the table's noise


def find_work_surface(
    points: np.ndarray, config: TabletopConfig, plane: SupportPlane | None = None
) -> WorkSurface | None:
    """The table under the objects (``points``: (H, W, 3) organised, NaN where missing), or
    None when no plane faces the camera. ``plane``: the support plane when it is known
    already (found on the frame at full size), else it is searched for in ``points``."""
    h, w = points.shape[:2]
    flat = points.reshape(-1, 3)
    valid = np.isfinite(flat[:, 2]) & (flat[:, 2] <= config.max_depth_m)
    pts = flat[valid]
    if len(pts) < 100:
        return None
    plane = plane if plane is not None else find_support_plane(pts, config)
    if plane is None:
        return None
    height = np.full(h * w, np.nan)
    height[valid] = plane.height(pts)
    basis = plane_basis(plane.normal)
    planar = pts @ basis.T
    is_table = np.abs(height[valid]) <= config.plane_threshold_m
    grid, lo = table_region(planar[is_table], config.table_cell_m, config.support_margin_m)
    over = np.zeros(h * w, dtype=bool)
    near = np.zeros(h * w, dtype=bool)
    over[valid], near[valid] = over_grids(
        grid, lo, planar, config.table_cell_m, (0.0, config.object_reach_m)
    )
    noise = height_noise_floor(np.nan_to_num(flat[:, 2]), config)
    along = np.full((h * w, 2), np.nan)
    along[valid] = planar
    return WorkSurface(
        plane,
        height.reshape(h, w),
        along.reshape(h, w, 2),
        over.reshape(h, w),
        near.reshape(h, w),
        noise.reshape(h, w),
    )
