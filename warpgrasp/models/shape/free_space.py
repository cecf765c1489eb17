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
    """The free space of many clouds at once, for a batched fit: every crop in one flat table,
    so one step's penalty is one vectorised gather whatever the number of clouds. A cloud
    without free space (None) gets a zero crop: no penalty.

    Each pixel's row of the table holds its bilinear cell's coefficients, so that the
    interpolated distance at (i + fv, j + fu) is ``c0 + c1·fu + fv·(c2 + c3·fu)``: one gather
    of four numbers rather than four gathers and their index arithmetic (measured at 564
    starts x 300 points, forward and backward: see ``penalty``)."""

    def __init__(self, spaces: list[FreeSpace | None], dtype: torch.dtype = torch.float32):
        # each crop once: the categories a cloud is named by all share its free space
        distinct = list({id(f): f for f in spaces}.values())
        index = {id(f): i for i, f in enumerate(distinct)}
        which = [index[id(f)] for f in spaces]
        tables, sizes = [], []
        for f in distinct:
            d = np.zeros((2, 2), np.float32) if f is None else np.asarray(f.dist_px, np.float32)
            # at least one whole cell, repeating the edge
            d = np.pad(d, ((0, max(0, 2 - d.shape[0])), (0, max(0, 2 - d.shape[1]))), "edge")
            a = d
            b = np.concatenate([d[:, 1:], d[:, -1:]], 1)  # right neighbour (edge repeated)
            c = np.concatenate([d[1:], d[-1:]], 0)  # lower neighbour
            e = np.concatenate([c[:, 1:], c[:, -1:]], 1)  # lower right
            tables.append(np.stack([a, b - a, c - a, a - b - c + e], -1).reshape(-1, 4))
            sizes.append(d.shape)
        size: np.ndarray = np.array(sizes)[which]  # (B, 2) rows, cols
        self.table = torch.as_tensor(np.concatenate(tables), dtype=dtype)  # (P, 4)
        starts = np.concatenate([[0], np.cumsum(np.array(sizes).prod(1))[:-1]])
        self.offset = torch.as_tensor(starts[which])
        self.h = torch.as_tensor(size[:, 0])
        self.w = torch.as_tensor(size[:, 1])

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
        self._owner: torch.Tensor | None = None
        self._cols: tuple[torch.Tensor, ...] = ()

    def _per_start(self, owner: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Each start's camera and crop constants, (S, 1) each. A fit calls ``penalty`` with the
        same ``owner`` tensor until it prunes, so they are gathered once per ``owner``, not per
        step (a dozen small gathers a step was a tenth of a refine's dispatch). The crop's
        sizes come as floats: the cell arithmetic stays in one dtype (no int-to-float copies
        a step; measured 4% of the naming fits' time on tabletop_00, same bits)."""
        if self._owner is not owner:
            w, h = self.w.to(self.fx.dtype), self.h.to(self.fx.dtype)
            floats = torch.stack(
                [
                    *(self.fx, self.fy, self.cx, self.cy),
                    *(self.u_lo, self.v_lo, self.u_hi, self.v_hi),
                    *(w, w - 2, h - 2, 2.0 / (self.fx + self.fy)),
                ]
            )[:, owner, None]
            self._cols = (*floats.unbind(0), self.offset[owner, None])
            self._owner = owner
        return self._cols

    def penalty(self, points: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
        """Squared metric distance (S, M) by which camera-frame points (S, M, 3) of cloud
        ``owner`` (S,) reach into its free space: the pixel distance, bilinear in the
        projection, times depth over focal length; zero off the image and behind the camera.
        Off the crop, the nearest border pixel's distance."""
        return self.penalty_and_gradient(points, owner)[0]

    def penalty_and_gradient(
        self, points: torch.Tensor, owner: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``penalty`` (S, M) and its gradient with respect to the points (S, M, 3), by hand
        rather than by autograd: the fit takes a step on it every iteration, and autograd
        recorded and replayed the chain below op by op (the derivative is a dozen elementwise
        products; a test checks it against central differences)."""
        fx, fy, cx, cy, u_lo, v_lo, u_hi, v_hi, w, w_2, h_2, per_px, offset = self._per_start(owner)
        x, y, z_raw = points.detach().unbind(-1)
        z = z_raw.clamp_min(1e-3)
        u = fx * x / z + cx
        v = fy * y / z + cy
        seen = (z_raw > 1e-3) & (u >= u_lo) & (u < u_hi) & (v >= v_lo) & (v < v_hi)
        # the cell (its top-left pixel) under each projection, inside the crop
        j0 = torch.minimum(u.floor().clamp_min_(0.0), w_2)
        i0 = torch.minimum(v.floor().clamp_min_(0.0), h_2)
        # its row in the crop (exact in float32: a crop has far fewer than 2^24 pixels), read
        # by index_select on the flat rows (2.5x faster than indexing by an (S, M) tensor:
        # 0.20 against 0.51 ms at 202 x 300 points)
        row = (torch.addcmul(j0, i0, w).long() + offset).reshape(-1)
        c0, c1, c2, c3 = self.table.index_select(0, row).reshape(*u.shape, 4).unbind(-1)
        # position inside the cell; clamped to it off the crop (the border's distance, flat)
        fu_raw, fv_raw = u - j0, v - i0
        fu, fv = fu_raw.clamp(0.0, 1.0), fv_raw.clamp(0.0, 1.0)
        dist = c0 + c1 * fu + fv * (c2 + c3 * fu)  # pixels
        metres = dist * z * per_px
        pen = torch.where(seen, metres.square(), 0.0)
        # d pen = 2·metres·per_px·(z·d dist + dist·dz), d dist = (c1 + c3·fv)·du + (c2 + c3·fu)·dv
        g = torch.where(seen, 2.0 * metres * per_px, 0.0)
        inside_u = (fu_raw >= 0.0) & (fu_raw <= 1.0)  # where the clamp passes the gradient on
        inside_v = (fv_raw >= 0.0) & (fv_raw <= 1.0)
        g_u = torch.where(inside_u, g * z * (c1 + c3 * fv), 0.0)
        g_v = torch.where(inside_v, g * z * (c2 + c3 * fu), 0.0)
        # u = fx·x/z + cx: du/dx = fx/z, du/dz = -(u - cx)/z (likewise v); g is 0 wherever the
        # clamp of z to 1 mm acts, as nothing there is seen
        g_x = g_u * fx / z
        g_y = g_v * fy / z
        g_z = g * dist - (g_u * (u - cx) + g_v * (v - cy)) / z
        return pen, torch.stack([g_x, g_y, g_z], -1)
