"""Free space: where the frame shows an object's surface cannot be, for the shape fit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class FreeSpace:
    """Where an object's surface cannot be: the pixels around it where the camera saw past it
    (table or background behind), as each pixel's distance to the nearest pixel the object may
    cover (its mask, pixels without depth, and occluders in front of it). A completed shape
    that reaches into those pixels contradicts the frame: the shape fit penalises it, which
    pins the hidden extent of a box whose top face was seen whole.

    A crop of the image: pixel (u, v) is ``dist_px[v - y0, u - x0]``; u, v off the crop read
    the nearest border pixel, and off the image (``width`` x ``height``) nothing: what the camera
    did not see is allowed."""

    dist_px: np.ndarray  # (h, w) float32
    x0: int
    y0: int
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


class FreeSpaceBatch:
    """The free space of many clouds at once, for a batched fit: every crop in one flat
    tensor, so one step's penalty is a few vectorised gathers whatever the number of clouds.
    A cloud without free space (None) gets a single zero pixel: no penalty."""

    def __init__(self, spaces: list[FreeSpace | None], dtype: torch.dtype = torch.float32):
        images = [np.zeros((1, 1), np.float32) if f is None else f.dist_px for f in spaces]
        sizes = np.array([im.shape for im in images])  # (B, 2) rows, cols
        self.flat = torch.as_tensor(np.concatenate([im.ravel() for im in images]), dtype=dtype)
        self.offset = torch.as_tensor(np.concatenate([[0], np.cumsum(sizes.prod(1))[:-1]]))
        self.h = torch.as_tensor(sizes[:, 0])
        self.w = torch.as_tensor(sizes[:, 1])

        def column(get, default: float) -> torch.Tensor:
            return torch.as_tensor([default if f is None else get(f) for f in spaces], dtype=dtype)

        self.fx = column(lambda f: f.fx, 1.0)
        self.fy = column(lambda f: f.fy, 1.0)
        self.cx = column(lambda f: f.cx - f.x0, 0.0)  # principal point in crop pixels
        self.cy = column(lambda f: f.cy - f.y0, 0.0)
        # the image's bounds in crop pixels: projections outside them carry no penalty
        self.u_lo = column(lambda f: -f.x0, -1e9)
        self.v_lo = column(lambda f: -f.y0, -1e9)
        self.u_hi = column(lambda f: f.width - f.x0, 1e9)
        self.v_hi = column(lambda f: f.height - f.y0, 1e9)
        self.any = any(f is not None for f in spaces)

    def penalty(self, points: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
        """Squared metric distance (S, M) by which camera-frame points (S, M, 3) of cloud
        ``owner`` (S,) reach into its free space: the pixel distance, bilinear in the
        projection (so that it has a gradient), times depth over focal length; zero off the
        image and behind the camera."""
        z = points[..., 2].clamp_min(1e-3)
        fx, fy = self.fx[owner, None], self.fy[owner, None]
        h, w = self.h[owner, None], self.w[owner, None]
        u = fx * points[..., 0] / z + self.cx[owner, None]
        v = fy * points[..., 1] / z + self.cy[owner, None]
        seen = (
            (points[..., 2] > 1e-3)
            & (u >= self.u_lo[owner, None])
            & (u < self.u_hi[owner, None])
            & (v >= self.v_lo[owner, None])
            & (v < self.v_hi[owner, None])
        ).detach()
        u, v = u.clamp(min=0), v.clamp(min=0)
        u = torch.minimum(u, (w - 1).to(u.dtype))
        v = torch.minimum(v, (h - 1).to(v.dtype))
        j0 = torch.minimum(u.detach().floor().long(), (w - 2).clamp(min=0))
        i0 = torch.minimum(v.detach().floor().long(), (h - 2).clamp(min=0))
        fu, fv = u - j0, v - i0
        j1 = torch.minimum(j0 + 1, w - 1)
        i1 = torch.minimum(i0 + 1, h - 1)
        base = self.offset[owner, None]

        def at(i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
            return self.flat[base + i * w + j]

        dist = (at(i0, j0) * (1 - fu) + at(i0, j1) * fu) * (1 - fv) + (
            at(i1, j0) * (1 - fu) + at(i1, j1) * fu
        ) * fv
        return torch.where(seen, (dist * z * 2.0 / (fx + fy)).square(), 0.0)
