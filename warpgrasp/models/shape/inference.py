"""Warp inference (METHOD.md §2): pose, per-axis scale and shape latent of a category model
fitted to an observed partial cloud.

Same objective as the paper — mean squared distance from each observed point to the nearest
model point, plus ``beta · max |X|²`` against growing — with these changes, each measured in
``bench/shape_fit.py`` (docs/BENCHMARKS.md):

* nearest neighbours are found without gradient and the loss is taken on the matched pairs.
  The gradient of ``min_l |p - X_l|²`` *is* the gradient at the arg-min, so this is the same
  descent direction at a fraction of the cost (no backward pass through the distance matrix);
* the latent is optimised in units of each component's standard deviation, with a weak
  Gaussian prior, so that Adam's step means the same for every component and partial views do
  not pull the shape to implausible extremes;
* starts are spread evenly (the 24 axis permutations of the cloud's principal frame, or yaws
  about the known up axis) rather than drawn at random, and losing starts are dropped by
  successive halving;
* coarse-to-fine: few points while many starts are alive, more for the survivors;
* ``fit_batch`` runs many (model, cloud) pairs in one optimisation, so naming an object by
  fitting every plausible category costs one set of steps, not one per category;
* the gradient is written out (``_loss``), autograd left with the rotation's few small ops.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Literal, NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from .free_space import FreeSpace, FreeSpaceBatch
from .model import ShapeModel, yaw_symmetry
from .rotations import (
    align_vectors,
    gram_schmidt,
    octahedral_group,
    principal_frame,
    random_rotations,
)

Mode = Literal["so3", "hemisphere", "upright"]
MODES: tuple[str, ...] = ("so3", "hemisphere", "upright")


@dataclass(frozen=True)
class FitConfig:
    """Parameters of warp inference. Defaults are the measured speed/accuracy sweet spot."""

    mode: Mode = "so3"
    starts: int | None = (
        None  # None: 24 for so3/hemisphere (the principal-frame permutations), 12 upright
    )
    coarse_steps: int = 60  # Adam steps on few points, with successive halving
    fine_steps: int = 40  # Adam steps on more points for the survivors
    survivors: int = 2  # starts left for the fine stage
    coarse_model_points: int = 400
    fine_model_points: int = 2000
    observed_points: int = 500  # observed cloud subsample per step
    # the fit's reported distance (and the choice between its last starts) on at most this many
    # of the cloud's points, exactly (None: all). The KD-tree queries of every start that
    # finishes were a sixth of the naming fits' time at 4,000 points; a fixed random 1,000
    # estimate a mean distance to about 0.05 mm, well inside the ratios naming ranks by
    final_observed_points: int | None = None
    lr: float = 0.02
    # The paper's beta (object-size term) is 1e-2; measured on held-out mugs it shrinks the
    # completed shape (5.4 mm Chamfer vs 2.9 mm at 3e-4), so we keep it only as a weak guard.
    size_weight: float = 3e-4
    latent_prior: float = 1e-4  # weight of mean(z²) with z the latent in standard deviations
    max_tilt_deg: float = 10.0  # upright mode: tilt allowed away from the up axis
    # weight of the mean squared reach of model points into the frame's free space (clouds that
    # come with one, see FreeSpace): pins the hidden extent of what was seen past
    free_space_weight: float = 0.3
    # weight of the squared gap between the support plane and the model's lowest point, for
    # clouds seen resting on it (``fit_batch``'s ``support``): a box seen from 55 degrees up,
    # its sides shown only down to 6 mm over the table, was fitted 9-22 mm over it (SYNTHETIC,
    # 6 rendered boxes; 2-6 mm at this weight). At 0.1 (0.2-1.9 mm) the simulated grasp bench
    # on the REAL household meshes lost two grasps and a REAL frame's mug became a cup; at
    # 0.03 neither
    support_weight: float = 0.03
    # pairs that compete for one cloud (``fit_batch``'s ``rivals``): at each halving, a pair
    # whose best start's objective is this many times its cloud's best pair's stops there
    # (None: every pair runs to the end)
    race_ratio: float | None = None
    seed: int = 0

    @property
    def num_starts(self) -> int:
        if self.starts is not None:
            return max(1, int(self.starts))
        return 12 if self.mode == "upright" else 24


@dataclass
class ShapeFit:
    """A fitted instance. ``pose`` maps canonical (scaled) coordinates to the cloud's frame:
    ``x_cloud = pose[:3, :3] @ (scale * x_canon) + pose[:3, 3]``."""

    pose: np.ndarray  # (4, 4)
    scale: np.ndarray  # (3,)
    latent: np.ndarray  # (L,)
    loss: float  # final objective on all points (m²)
    observed_chamfer_m: float  # mean distance observed -> completed surface (m)
    completed: np.ndarray  # (N, 3) all canonical points, fitted, in the cloud's frame
    vertices: np.ndarray  # (V, 3) mesh vertices in the cloud's frame
    faces: np.ndarray  # (F, 3)
    seconds: float
    model_name: str
    mode: str
    steps: int = 0  # optimisation steps run (fewer than configured: it lost a race)

    @property
    def extents(self) -> np.ndarray:
        """Axis-aligned size of the completed object in its own (canonical) frame, metres."""
        local = (self.completed - self.pose[:3, 3]) @ self.pose[:3, :3]
        return local.max(0) - local.min(0)


def _adam_step(
    p: torch.Tensor,
    g: torch.Tensor,
    m: torch.Tensor,
    v: torch.Tensor,
    step: int,
    lr: float,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> None:
    """In-place Adam on a per-start parameter tensor; hand-written so that a start's state can be
    dropped by plain indexing when successive halving prunes it."""
    m.mul_(b1).add_(g, alpha=1 - b1)
    v.mul_(b2).addcmul_(g, g, value=1 - b2)
    mhat = m / (1 - b1**step)
    vhat = v / (1 - b2**step)
    p.sub_(lr * mhat / (vhat.sqrt() + eps))


def _rot_z(theta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(theta), torch.sin(theta)
    z, o = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*theta.shape, 3, 3)


def _rot_xy(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation about x by a, then about y by b: a small tilt. (S,) -> (S, 3, 3)"""
    ca, sa, cb, sb = torch.cos(a), torch.sin(a), torch.cos(b), torch.sin(b)
    z, o = torch.zeros_like(a), torch.ones_like(a)
    rx = torch.stack([o, z, z, z, ca, -sa, z, sa, ca], -1).reshape(-1, 3, 3)
    ry = torch.stack([cb, z, sb, z, o, z, -sb, z, cb], -1).reshape(-1, 3, 3)
    return ry @ rx


# The fit runs in float32: centred clouds are within a metre, so float32 resolves well under a
# micrometre, and every step moves half the bytes of float64 (measured: quick fits about 1.3x
# faster; fitted distances within 0.3 mm of float64's, the spread between seeds).
DTYPE = torch.float32


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=DTYPE)


# Distances per chunk of the nearest-neighbour search: a chunk's block (8 MB) stays in the last
# level cache, and holds several pairs' (K, M) blocks, so that a step's search is a few
# batched products rather than one per start. Measured on the 2-core Xeon (120 starts x 300
# x 300): one (S, K, M) block (43 MB) 32 ms, chunks of 2^19 distances 11 ms. On the 2-core
# AMD EPYC (32 MB L3), interleaved, median of 20 (starts x observed x model points):
# 202 x 300 x 300 12.4 -> 9.0 ms, 38 x 300 x 1000 14.4 -> 5.2, 20 x 500 x 1000 6.9 -> 4.2
# from 2^19 to 2^21 (2^22 and 2^23 slower again)
NN_CHUNK = 1 << 21


def nearest_indices(obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Index of the nearest x point for every obs point, per batch: (S, K, 3), (S, M, 3) ->
    (S, K).

    Squared distances come from one batched matmul of augmented coordinates,
    [o, |o|², 1] · [-2x, 1, |x|²] = |o - x|², searched in cache-sized chunks. The arg-min is
    packed into the distances: a non-negative float32 orders as its int32 bits, so the low
    ceil(log2 M) mantissa bits are replaced by the column index and one integer ``amin`` gives
    both. Why not ``min(-1)``: torch's CPU min-with-index was 3/4 of the search (measured at
    564 x 300 x 300: 43 ms -> 20 ms; 94 x 300 x 1000: 20 -> 14 ms). The price: ties within a
    relative 2^(bits-23) of the smallest squared distance go to the lower index: at M = 2000 a
    neighbour as near as the nearest to 1.2e-4 of the distance (0.1 um at 1 mm)."""
    s, k, _ = obs.shape
    m = x.shape[1]
    bits = max(1, (m - 1).bit_length())
    if bits > 16:
        raise ValueError(f"nearest_indices: {m} points per batch; at most 65536")
    low = (1 << bits) - 1
    column = torch.arange(m, dtype=torch.int32)
    ones_o = torch.ones(s, k, 1, dtype=obs.dtype)
    ones_x = torch.ones(s, m, 1, dtype=x.dtype)
    o_aug = torch.cat([obs, obs.square().sum(-1, keepdim=True), ones_o], -1)  # (S, K, 5)
    x_aug = torch.cat([-2.0 * x, ones_x, x.square().sum(-1, keepdim=True)], -1)  # (S, M, 5)
    x_aug = x_aug.transpose(1, 2)  # (S, 5, M)

    def packed_argmin(d2: torch.Tensor) -> torch.Tensor:
        # rounding can leave a squared distance at -1e-9: its bits read as a negative int, so
        # it wins, as it should (it is 0, and any of several zeros is as near)
        bits_ = d2.view(torch.int32)
        bits_.bitwise_and_(~low).bitwise_or_(column)
        return bits_.amin(-1).bitwise_and_(low).long()

    if k * m <= NN_CHUNK:  # several whole batches per chunk
        c = NN_CHUNK // (k * m)
        return torch.cat(
            [packed_argmin(torch.bmm(o_aug[i : i + c], x_aug[i : i + c])) for i in range(0, s, c)]
        )
    rows = max(1, NN_CHUNK // m)  # observed points per chunk, one batch at a time
    out = torch.empty(s, k, dtype=torch.long)
    for i in range(s):
        for j in range(0, k, rows):
            out[i, j : j + rows] = packed_argmin(o_aug[i, j : j + rows] @ x_aug[i])
    return out


def observed_distances(pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """For each (model points (N, 3), observed points (K, 3)): every observed point's distance
    to its nearest model point (K,), exact (a KD-tree per model). The trees are built and
    queried on as many threads as there are cores: scipy releases the GIL for both (measured
    on the 2-core Xeon, 60 trees of 11,000 points queried by 4,000: 253 ms on one thread, 139
    ms on two), where ``query(workers=2)`` parallelises only the query and competes with
    torch's spinning OpenMP threads just after a step. Leaves of 32 points rather than 16:
    the build is most of the cost, and 11,000 points build in 1.5 ms rather than 2.0 (the
    query of 1,000 the same 1.0 ms; measured)."""

    def one(pair: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        model, observed = pair
        tree = cKDTree(model, leafsize=32, balanced_tree=False, compact_nodes=False)
        return tree.query(observed)[0]

    threads = min(len(pairs), os.cpu_count() or 1)
    if threads <= 1:
        return [one(p) for p in pairs]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(one, pairs))


class _Starts:
    """Per-start parameters, Adam state and per-start constants, prunable by index.

    ``fixed`` is the rotation a start's parameters act on: the principal-frame start for
    so3/hemisphere, the model-up -> cloud-up alignment for upright. ``model`` indexes the model
    a start fits, ``owner`` the cloud, ``obs`` (S, K, 3) the cloud's observed subsample."""

    def __init__(
        self,
        params: dict[str, torch.Tensor],
        fixed: torch.Tensor,
        model: torch.Tensor,
        owner: torch.Tensor,
        obs: torch.Tensor,
    ):
        self.params = params
        self.fixed, self.model, self.owner, self.obs = fixed, model, owner, obs
        for p in self.params.values():
            p.requires_grad_(True)
        self.m: dict[str, torch.Tensor] = {}
        self.v: dict[str, torch.Tensor] = {}
        self.reset_moments()

    def keep(self, idx: torch.Tensor) -> None:
        self.params = {
            k: v[idx].detach().clone().requires_grad_(True) for k, v in self.params.items()
        }
        self.m = {k: v[idx] for k, v in self.m.items()}
        self.v = {k: v[idx] for k, v in self.v.items()}
        self.fixed, self.model = self.fixed[idx], self.model[idx]
        self.owner, self.obs = self.owner[idx], self.obs[idx]

    def reset_moments(self) -> None:
        self.m = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in self.params.items()}
        self.step = 0

    def adam(self, lr: float) -> None:
        self.step += 1
        with torch.no_grad():
            for k, p in self.params.items():
                assert p.grad is not None
                _adam_step(p, p.grad, self.m[k], self.v[k], self.step, lr)
                p.grad = None


class _Points(NamedTuple):
    """A step's model points and what their backward pass needs."""

    x: torch.Tensor  # (S, M, 3) in the cloud's (centred) frame, detached
    shape: torch.Tensor  # (S, M, 3) canonical, before scale and pose
    rot: torch.Tensor  # (S, 3, 3), in autograd's graph of the rotation parameters
    # per model in the batch: its index, its starts (consecutive), its PCA rows at the step's
    # indices (M * 3, L)
    groups: list[tuple[int, int, torch.Tensor]]


class _Support(NamedTuple):
    """Where the clouds seen resting on the support plane have it."""

    up: torch.Tensor  # (3,) the plane's normal, in the clouds' frame
    floor: torch.Tensor  # (B,) per cloud, the plane's height along ``up`` in its centred frame,
    # NaN where the cloud is not seen resting on it


class _ModelStack:
    """One or more category models whose starts share every optimisation step (one step's
    dispatch costs about 2 ms on a CPU, as much as the arithmetic of a small batch: measured
    0.2 s fixed cost per refine call)."""

    def __init__(self, fitters: list[ShapeFitter]):
        self.fitters = fitters
        self.sizes = [f.model.num_points for f in fitters]
        # every start carries a latent this long; a model with fewer components uses its first
        self.latent_dim = max(f.model.num_components for f in fitters)

    def subsample(self, rngs: list[np.random.Generator], count: int) -> torch.Tensor:
        """The same number of random canonical indices for every model: (C, M)."""
        m = min(count, *self.sizes)
        return torch.as_tensor(
            np.stack([r.choice(n, m, replace=False) for r, n in zip(rngs, self.sizes, strict=True)])
        )

    def points(self, st: _Starts, idx: torch.Tensor, cfg: FitConfig) -> _Points:
        """Model points at canonical indices idx (C, M) for every start: (S, M, 3), with what
        ``backward`` needs. The starts are grouped by model (``fit_batch`` orders them so), and
        each group is computed as a fit of that model alone computes it (a pair's result
        depends on the batch only through BLAS rounding; see the test)."""
        p = {k: v.detach() for k, v in st.params.items()}
        shapes: list[torch.Tensor] = []
        groups: list[tuple[int, int, torch.Tensor]] = []
        start = 0
        for c, count in enumerate(torch.bincount(st.model, minlength=len(self.fitters)).tolist()):
            if count == 0:
                continue
            f = self.fitters[c]
            lat = f.model.num_components
            zs = p["z"][start : start + count, :lat] * f._std  # (S_c, L) latent in model units
            # index_select: 2.5x faster than indexing by a tensor (measured on the free space's)
            basis = f._comp_rows.index_select(0, idx[c]).reshape(-1, lat)  # (M * 3, L)
            offsets = (zs @ basis.T).reshape(count, -1, 3)  # (S_c, M, 3)
            shapes.append(f._canon.index_select(0, idx[c]) + offsets)
            groups.append((c, count, basis))
            start += count
        shape = shapes[0] if len(shapes) == 1 else torch.cat(shapes)
        rot = _rotation(st, cfg)  # (S, 3, 3), in autograd's graph of the rotation parameters
        x = (shape * p["scale"][:, None, :]) @ rot.detach().transpose(1, 2) + p["t"][:, None, :]
        return _Points(x, shape, rot, groups)

    def backward(self, st: _Starts, pts: _Points, grad_x: torch.Tensor) -> None:
        """Accumulate the start parameters' gradients from the points' (S, M, 3), by hand down
        to the rotation, by autograd through the rotation's few small (S, 3, 3) ops (through
        autograd, this chain's backward pass was an eighth of tabletop_00's naming fits)."""
        p = st.params
        rot = pts.rot.detach()
        scale = p["scale"].detach()
        # x = (shape · scale) Rᵀ + t
        grad_y = grad_x @ rot  # (S, M, 3), the gradient of y = shape · scale
        grads = {
            "t": grad_x.sum(1),
            "scale": (grad_y * pts.shape).sum(1),
        }
        grad_rot = grad_x.transpose(1, 2) @ (pts.shape * scale[:, None, :])  # (S, 3, 3)
        grad_shape = grad_y * scale[:, None, :]
        grad_z = torch.zeros_like(p["z"])
        start = 0
        for c, count, basis in pts.groups:  # offsets = (z · std) basisᵀ, per model's starts
            f = self.fitters[c]
            g = grad_shape[start : start + count].reshape(count, -1) @ basis  # (S_c, L)
            grad_z[start : start + count, : f.model.num_components] = g * f._std
            if f._scale_tie is not None:  # a round model's two horizontal scales move as one
                sg = grads["scale"][start : start + count]  # (S_c, 3), a view
                sg.copy_(sg @ f._scale_tie)
            start += count
        grads["z"] = grad_z
        for k, g in grads.items():
            before = p[k].grad
            p[k].grad = g if before is None else before + g
        pts.rot.backward(grad_rot)

    def all_points(self, st: _Starts, rot: torch.Tensor, s_i: int) -> np.ndarray:
        """Every canonical point of start s_i's model, fitted (N, 3); ``rot``: its rotation."""
        f = self.fitters[int(st.model[s_i])]
        p = {k: v[s_i].detach() for k, v in st.params.items()}
        with torch.no_grad():
            z = p["z"][: f.model.num_components] * f._std
            shape = f._canon + f._comp_rows @ z  # (N, 3, L) @ (L,) -> (N, 3)
            return ((shape * p["scale"]) @ rot.T + p["t"]).numpy().astype(np.float64)


def _rotation(st: _Starts, cfg: FitConfig) -> torch.Tensor:
    """Each start's rotation (S, 3, 3)."""
    p = st.params
    if "theta" in p:  # upright: base (model up -> cloud up) · small tilt · yaw
        tilt = np.deg2rad(cfg.max_tilt_deg) * torch.tanh(p["tilt"])
        return st.fixed @ _rot_xy(tilt[:, 0], tilt[:, 1]) @ _rot_z(p["theta"])
    return gram_schmidt(p["r6"]) @ st.fixed


def _loss(
    stack: _ModelStack,
    st: _Starts,
    idx: torch.Tensor,
    cfg: FitConfig,
    free: FreeSpaceBatch | None = None,
    centres: torch.Tensor | None = None,
    support: _Support | None = None,
    backward: bool = True,
) -> torch.Tensor:
    """Per-start objective (S,) on each start's observed points and the model indices idx;
    ``free`` with the clouds' ``centres`` (B, 3) adds the free-space term, ``support`` the
    support term. With ``backward``, its gradient is accumulated into the start parameters'
    ``.grad``.

    The gradient is written out (``_objective`` with respect to the model points, then
    ``_ModelStack.backward`` down to the parameters) and only the rotation's few small ops go
    through autograd, which recorded and replayed the rest op by op (a gather's scatter, the
    free-space projection, the pose and shape). Measured on tabletop_00's naming fits,
    interleaved in one process: 2.34 -> 1.69 s median, with the larger search chunks and
    index_select; the names the same on four draws of the annotated frames' clouds. Tests
    check the gradient against autograd's."""
    pts = stack.points(st, idx, cfg)
    loss, grad_x = _objective(pts.x, st, cfg, free, centres, support)
    if backward:
        stack.backward(st, pts, grad_x)
        z = st.params["z"]
        assert z.grad is not None
        z.grad.add_(z.detach(), alpha=2.0 * cfg.latent_prior / z.shape[1])  # mean(z²)'s
    return loss


def _objective(
    x: torch.Tensor,
    st: _Starts,
    cfg: FitConfig,
    free: FreeSpaceBatch | None,
    centres: torch.Tensor | None,
    support: _Support | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's objective per start (S,): observed -> nearest model point, size, latent
    prior, and the free-space reach, with its gradient with respect to the model points x
    (S, M, 3) (the prior's, in the latent alone, is the caller's)."""
    s, m, _ = x.shape
    k = st.obs.shape[1]
    nn = nearest_indices(st.obs, x)  # (S, K) nearest model point per observed point
    gather_at = nn[..., None].expand(-1, -1, 3)
    residual = torch.gather(x, 1, gather_at) - st.obs  # (S, K, 3)
    fit = residual.square().sum(-1).mean(-1)
    grad = torch.zeros_like(x).scatter_add_(1, gather_at, residual * (2.0 / k))
    reach2, far = x.square().sum(-1).max(-1)  # size: the farthest point's squared reach
    rows = torch.arange(s)
    grad[rows, far] += (2.0 * cfg.size_weight) * x[rows, far]
    prior = st.params["z"].detach().square().mean(-1)
    out = fit + cfg.size_weight * reach2 + cfg.latent_prior * prior
    if free is not None and centres is not None and free.any and cfg.free_space_weight > 0:
        reach, grad_reach = free.penalty_and_gradient(x + centres[st.owner][:, None, :], st.owner)
        out = out + cfg.free_space_weight * reach.mean(-1)
        grad.add_(grad_reach, alpha=cfg.free_space_weight / m)
    if support is not None and cfg.support_weight > 0:
        gap, low = support_gap(x, support.up, support.floor[st.owner])  # (S,), (S,)
        out = out + cfg.support_weight * gap.square()
        grad[rows, low] += (2.0 * cfg.support_weight) * gap[:, None] * support.up
    return out, grad


def support_gap(
    x: torch.Tensor, up: torch.Tensor, floor: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """How far each start's lowest model point along ``up`` (3,), the support plane's normal
    (x (S, M, 3) in its cloud's centred frame) is above its ``floor`` (S,), the plane's height
    there (NaN: the cloud is not seen resting on the plane, gap 0); and that point's index.
    Signed: a fit sunk into the table is as wrong as one floating."""
    low_z, low = (x @ up).min(-1)
    gap = torch.where(torch.isfinite(floor), low_z - floor, torch.zeros_like(low_z))
    return gap, low


def round_scale_tie(up_axis: np.ndarray) -> np.ndarray | None:
    """The (3, 3) map that averages the scales of the two canonical axes across a round
    model's up axis (identity on the up axis), by which a fit ties them: a yaw-symmetric shape
    (a can, a bowl) stretched along one of them is an ellipse the model never learned, and one
    view cannot tell its depth from its width. None when the up axis is not a canonical axis."""
    up = np.abs(np.asarray(up_axis, float))
    k = int(np.argmax(up))
    if up[k] < 0.999 * np.linalg.norm(up):
        return None
    across = [i for i in range(3) if i != k]
    tie = np.eye(3)
    tie[np.ix_(across, across)] = 0.5
    return tie


class ShapeFitter:
    """Fits one category model to clouds. Holds the model's tensors so repeated fits are cheap."""

    def __init__(self, model: ShapeModel, config: FitConfig = FitConfig()):
        self.model = model
        self.config = config
        n = model.num_points
        self._canon = _tensor(model.canonical_points + model.pca_mean.reshape(n, 3))
        self._std = _tensor(np.sqrt(np.maximum(model.explained_variance, 1e-12)))
        # the PCA basis one row per point (N, 3, L): a subsample is a gather of whole rows
        # (measured: indexing an (L, N, 3) layout's middle axis was the refine's top op)
        self._comp_rows = (
            _tensor(model.pca_components.reshape(-1, n, 3)).permute(1, 2, 0).contiguous()
        )
        # measured, not assumed, so a user's model gets it too; upright starts rely on it
        self.yaw_order = yaw_symmetry(model)
        # a round model's two horizontal scales are one (round_scale_tie: a map of the scale
        # gradient, one op a step), when its metadata says its category's real instances are
        # round, not only its training shapes
        round_ = self.yaw_order == 0 and bool(model.metadata.get("round_section", False))
        tie = round_scale_tie(model.up_axis) if round_ else None
        self._scale_tie = None if tie is None else _tensor(tie)

    # --- starts -----------------------------------------------------------------------------
    def _init_starts(
        self,
        cloud: np.ndarray,
        up: np.ndarray | None,
        rng: np.random.Generator,
        cfg: FitConfig,
        lat: int,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Parameters (latent padded to ``lat`` components) and fixed rotations of the starts.
        Upright starts spread over the yaws that differ for this model: one start for a shape
        every yaw maps onto itself, a half turn's share of them for a 2-fold one."""
        s = cfg.num_starts
        period = 2 * np.pi
        if cfg.mode == "upright":
            if up is None:
                raise ValueError("upright mode needs the up direction (support-plane normal)")
            if self.yaw_order == 0:
                s = 1
            elif self.yaw_order > 1:
                period /= self.yaw_order
                s = int(np.ceil(s / self.yaw_order))
        common = {
            "z": torch.zeros(s, lat, dtype=DTYPE),
            "scale": torch.ones(s, 3, dtype=DTYPE),
            "t": torch.zeros(s, 3, dtype=DTYPE),
        }
        if cfg.mode == "upright":
            assert up is not None  # checked above
            base = _tensor(align_vectors(self.model.up_axis, up))
            theta = _tensor(np.arange(s) * (period / s) + rng.uniform(0, period / s))
            params = {**common, "theta": theta, "tilt": torch.zeros(s, 2, dtype=DTYPE)}
            return params, base.expand(s, 3, 3).clone()
        init = self._initial_rotations(cloud, up, s, rng, cfg.mode)
        r6 = torch.eye(3, dtype=DTYPE)[:2].expand(s, 2, 3).clone()
        return {**common, "r6": r6}, _tensor(init)

    def _start_from(
        self,
        params: dict[str, torch.Tensor],
        fixed: torch.Tensor,
        fit: ShapeFit,
        centre: np.ndarray,
    ) -> torch.Tensor:
        """Set the (single) start to an earlier fit's parameters; returns its fixed rotation."""
        with torch.no_grad():
            lat = len(fit.latent)
            params["z"][:] = 0.0
            params["z"][:, :lat] = _tensor(fit.latent) / self._std
            scale = _tensor(fit.scale)
            # round: one horizontal scale (the mean of an untied fit's two)
            params["scale"][:] = scale if self._scale_tie is None else scale @ self._scale_tie
            params["t"][:] = _tensor(fit.pose[:3, 3] - centre)
            rot = _tensor(fit.pose[:3, :3])
            if "theta" in params:  # upright: the yaw of base^T R (the small tilt restarts at 0)
                m = fixed[0].T @ rot
                params["theta"][:] = torch.atan2(m[1, 0], m[0, 0])
                params["tilt"][:] = 0.0
                return fixed
            params["r6"][:] = torch.eye(3, dtype=DTYPE)[:2]
            return rot[None].expand(len(fixed), 3, 3).clone()

    def _initial_rotations(
        self, cloud: np.ndarray, up: np.ndarray | None, s: int, rng: np.random.Generator, mode: str
    ) -> np.ndarray:
        """so3: the 24 axis permutations between model and cloud principal frames (then random);
        hemisphere: random rotations that keep the model's up axis in the upper hemisphere."""
        model_frame = principal_frame(self.model.canonical_points)
        if mode == "so3":
            base = principal_frame(cloud) @ octahedral_group() @ model_frame.T  # (24, 3, 3)
            extra = random_rotations(max(0, s - len(base)), rng)
            return np.concatenate([base, extra])[:s]
        upv = (
            np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
        )
        out: list[np.ndarray] = []
        while len(out) < s:
            for r in random_rotations(4 * s, rng):
                if (r @ self.model.up_axis) @ upv > 0.0:
                    out.append(r)
        return np.stack(out[:s])

    # --- the fit ----------------------------------------------------------------------------
    def fit(
        self,
        cloud: np.ndarray,
        up: np.ndarray | None = None,
        config: FitConfig | None = None,
        free_space: FreeSpace | None = None,
        support: float | None = None,
    ) -> ShapeFit:
        """Fit the model to ``cloud`` (K, 3) metres. ``up``: the support-plane normal in the
        cloud's frame (needed for upright mode, used by hemisphere mode); ``free_space``: where
        the frame the cloud came from shows the object is not; ``support``: the support
        plane's offset, where the cloud is seen resting on it (see ``fit_batch``)."""
        return fit_batch(
            [self], [cloud], up, config or self.config, free_space=[free_space], support=[support]
        )[0]

    def fit_many(
        self,
        clouds: list[np.ndarray],
        up: np.ndarray | None = None,
        config: FitConfig | None = None,
        init: list[ShapeFit] | None = None,
    ) -> list[ShapeFit]:
        """Fit several objects at once (same up direction): their starts share every step.

        ``init`` (one earlier fit of this model per cloud, e.g. a quick naming fit) refines
        those instead of searching: one start per object, from its pose, scale and latent."""
        return fit_batch([self] * len(clouds), clouds, up, config or self.config, init)


def fit_batch(
    fitters: list[ShapeFitter],
    clouds: list[np.ndarray],
    up: np.ndarray | None,
    config: FitConfig,
    init: list[ShapeFit] | None = None,
    free_space: list[FreeSpace | None] | None = None,
    rivals: list[int] | None = None,
    support: list[float | None] | None = None,
) -> list[ShapeFit]:
    """Fit ``fitters[i]``'s model to ``clouds[i]`` for every i, all in one optimisation: the
    same result per pair as fitting it alone, at a fraction of the dispatch cost when the pairs
    are many (naming fits every plausible category to every object).

    ``init``: one earlier fit per pair to refine (one start each) instead of searching.
    ``free_space``: per pair, where the frame shows the cloud's object cannot be (or None).
    ``rivals``: per pair, the id of the cloud it competes for; with ``config.race_ratio``, a
    pair far behind its rivals at a halving stops there and returns its fit so far (naming
    needs the winner's fit, not how badly the losers lose).
    ``support``: per pair, the support plane's offset d (up · x + d = 0, ``up`` its normal)
    where the cloud is seen resting on it, else None: its fit's lowest point is held to it."""
    cfg = config
    if len(fitters) != len(clouds):
        raise ValueError(f"{len(fitters)} fitters for {len(clouds)} clouds")
    if not clouds:
        return []
    if init is not None:
        if len(init) != len(clouds):
            raise ValueError(f"init has {len(init)} fits for {len(clouds)} clouds")
        cfg = replace(cfg, starts=1, survivors=1)
    if free_space is not None and len(free_space) != len(clouds):
        raise ValueError(f"free_space has {len(free_space)} entries for {len(clouds)} clouds")
    if rivals is not None and len(rivals) != len(clouds):
        raise ValueError(f"rivals has {len(rivals)} entries for {len(clouds)} clouds")
    if support is not None and len(support) != len(clouds):
        raise ValueError(f"support has {len(support)} entries for {len(clouds)} clouds")
    if support is not None and up is None and any(d is not None for d in support):
        raise ValueError("support needs the up direction (the support plane's normal)")
    if config.race_ratio is not None and config.race_ratio <= 1.0:
        raise ValueError(f"race_ratio must be above 1, got {config.race_ratio}")
    if cfg.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {cfg.mode!r}")
    models = list(dict.fromkeys(fitters))  # distinct fitters, in order of first use
    order = sorted(range(len(fitters)), key=lambda i: models.index(fitters[i]))
    if order != list(range(len(fitters))):  # group the pairs by model (see _ModelStack.points)
        fits = fit_batch(
            [fitters[i] for i in order],
            [clouds[i] for i in order],
            up,
            config,
            None if init is None else [init[i] for i in order],
            None if free_space is None else [free_space[i] for i in order],
            None if rivals is None else [rivals[i] for i in order],
            None if support is None else [support[i] for i in order],
        )
        out: list[ShapeFit | None] = [None] * len(fits)
        for i, fit in zip(order, fits, strict=True):
            out[i] = fit
        return [f for f in out if f is not None]
    started = time.perf_counter()
    pts_list, centres = [], []
    for cloud in clouds:
        cloud = np.asarray(cloud, dtype=np.float64)
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            raise ValueError(f"cloud must be (N, 3), got {cloud.shape}")
        cloud = cloud[np.isfinite(cloud).all(1)]
        if len(cloud) < 10:
            raise ValueError(
                f"cloud has {len(cloud)} finite points; need at least 10 to fit a shape"
            )
        centres.append(cloud.mean(0))
        pts_list.append(cloud - centres[-1])
    # the points each pair's finish measures (a fixed subsample per pair, see the config)
    final_pts = [
        pts
        if cfg.final_observed_points is None or len(pts) <= cfg.final_observed_points
        else pts[
            np.random.default_rng([cfg.seed, 2]).choice(
                len(pts), cfg.final_observed_points, replace=False
            )
        ]
        for pts in pts_list
    ]
    stack = _ModelStack(models)
    which = [models.index(f) for f in fitters]
    lat = stack.latent_dim
    # per model, the same subsamples whatever else is in the batch
    model_rngs = [np.random.default_rng([cfg.seed, 1]) for _ in models]
    parts: list[tuple[dict[str, torch.Tensor], torch.Tensor]] = []
    obs_parts, owners, kinds = [], [], []
    for b, pts in enumerate(pts_list):
        rng = np.random.default_rng(cfg.seed)  # per pair: a batched fit equals a single one
        fitter = fitters[b]
        params, fixed = fitter._init_starts(pts, up, rng, cfg, lat)
        if init is not None:
            fixed = fitter._start_from(params, fixed, init[b], centres[b])
        k = cfg.observed_points
        pick = rng.choice(len(pts), k, replace=len(pts) < k) if len(pts) != k else np.arange(k)
        s_b = len(fixed)
        parts.append((params, fixed))
        obs_parts.append(_tensor(pts[pick])[None].expand(s_b, -1, -1))
        owners.append(torch.full((s_b,), b, dtype=torch.long))
        kinds.append(torch.full((s_b,), which[b], dtype=torch.long))
    st = _Starts(
        {key: torch.cat([p[key] for p, _ in parts]) for key in parts[0][0]},
        torch.cat([f for _, f in parts]),
        torch.cat(kinds),
        torch.cat(owners),
        torch.cat(obs_parts),
    )

    free = FreeSpaceBatch(free_space, DTYPE) if free_space is not None else None
    floors = None  # the support term's, and the same in float64 for the finish
    up_n = floor = np.zeros(0)
    if support is not None and up is not None and any(d is not None for d in support):
        up_n = np.asarray(up, dtype=np.float64)  # a unit normal, as the plane's offset is
        floor = np.array(
            [
                np.nan if d is None else -(up_n @ c + d)
                for d, c in zip(support, centres, strict=True)
            ]
        )
        floors = _Support(_tensor(up_n), _tensor(floor))
    extra = (free, _tensor(np.stack(centres)), floors)

    def finish(jobs: list[tuple[int, list[int]]], rot: torch.Tensor, steps: int) -> list[ShapeFit]:
        """Each job's pair b's fit: of its candidate starts, the one with the lowest objective
        on every point (measured: choosing by a 1,000-point subsample instead loses a mug's
        handle, median yaw error 2 -> 67 degrees)."""
        keys = [(b, s_i) for b, cands in jobs for s_i in cands]
        full = {(b, s_i): stack.all_points(st, rot[s_i], s_i) for b, s_i in keys}
        dists = dict(
            zip(keys, observed_distances([(full[k], final_pts[k[0]]) for k in keys]), strict=True)
        )
        out = []
        for b, cands in jobs:
            scored = []
            for s_i in cands:
                d, pts_full = dists[(b, s_i)], full[(b, s_i)]
                z = st.params["z"][s_i].detach().numpy().astype(np.float64)
                objective = (
                    np.mean(d**2)
                    + cfg.size_weight * np.max((pts_full**2).sum(1))
                    + cfg.latent_prior * np.mean(z**2)
                )
                if floors is not None and np.isfinite(floor[b]):
                    gap = np.min(pts_full @ up_n) - floor[b]
                    objective += cfg.support_weight * gap**2
                scored.append((float(objective), s_i, float(d.mean())))
            loss_b, best, mean_d = min(scored)
            out.append(fit_of(b, best, loss_b, mean_d, full[(b, best)], rot, steps))
        return out

    def fit_of(
        b: int,
        best: int,
        loss_b: float,
        mean_d: float,
        full: np.ndarray,
        rot: torch.Tensor,
        steps: int,
    ) -> ShapeFit:
        """Pair b's fit from its chosen start ``best`` (its points ``full``, centred)."""
        model = fitters[b].model
        pose = np.eye(4)
        pose[:3, :3] = rot[best].numpy()
        pose[:3, 3] = st.params["t"][best].detach().numpy() + centres[b]
        completed = full + centres[b]
        z_best = st.params["z"][best, : model.num_components].detach() * fitters[b]._std
        return ShapeFit(
            pose=pose,
            scale=st.params["scale"][best].detach().numpy().astype(np.float64),
            latent=z_best.numpy().astype(np.float64),
            loss=loss_b,
            observed_chamfer_m=mean_d,
            completed=completed,
            vertices=completed[: model.num_vertices],
            faces=model.faces,
            seconds=(time.perf_counter() - started) / len(pts_list),
            model_name=model.category,
            mode=cfg.mode,
            steps=steps,
        )

    done: dict[int, ShapeFit] = {}  # each pair's fit: when it lost the race, or at the end

    def prune(loss: torch.Tensor, keep_per_object: int, step: int) -> None:
        """Keep each pair's best starts; with a race, stop the pairs far behind their rivals."""
        loss = loss.detach()
        mine = [torch.nonzero(st.owner == b).ravel() for b in range(len(pts_list))]
        order = [m[torch.argsort(loss[m])] for m in mine]
        losers: set[int] = set()
        if cfg.race_ratio is not None and rivals is not None:
            best = {b: float(loss[o[0]]) for b, o in enumerate(order) if len(o)}
            lead: dict[int, float] = {}
            for b, v in best.items():
                lead[rivals[b]] = min(v, lead.get(rivals[b], np.inf))
            # a pair down to one start races from the second halving on: one start has no
            # other to fall back on while it converges slowly (a real cup's: 10 mm at the
            # first halving, 2.0 at the end, its cloud's best), and it costs a twelfth of a
            # many-start pair (measured on tabletop_00: 2% more time than racing it at once,
            # where waiting for the last halving cost 7.5% and named the same)
            losers = {
                b
                for b, v in best.items()
                if v > cfg.race_ratio * lead[rivals[b]]
                and (len(order[b]) > 1 or step >= one_start_race_from)
            }
        if losers:
            with torch.no_grad():
                rot = _rotation(st, cfg)
            lost = sorted(losers)
            done.update(
                zip(lost, finish([(b, [int(order[b][0])]) for b in lost], rot, step), strict=True)
            )
        st.keep(torch.cat([o[:keep_per_object] for b, o in enumerate(order) if b not in losers]))

    # coarse stage: successive halving down to `survivors` per object
    starts = cfg.num_starts
    halvings = max(0, int(np.ceil(np.log2(max(1, starts / max(1, cfg.survivors))))))
    prune_at = {int(cfg.coarse_steps * (i + 1) / (halvings + 1)) for i in range(halvings)}
    one_start_race_from = sorted(prune_at)[min(1, len(prune_at) - 1)] if prune_at else 0
    alive = starts
    for step in range(1, cfg.coarse_steps + 1):
        loss = _loss(stack, st, stack.subsample(model_rngs, cfg.coarse_model_points), cfg, *extra)
        st.adam(cfg.lr)
        if step in prune_at:
            alive = max(cfg.survivors, (alive + 1) // 2)
            prune(loss, alive, step)
    if alive > cfg.survivors:
        idx = stack.subsample(model_rngs, cfg.coarse_model_points)
        with torch.no_grad():
            loss = _loss(stack, st, idx, cfg, *extra, backward=False)
        prune(loss, cfg.survivors, cfg.coarse_steps)
    # fine stage: more model points, smaller steps
    st.reset_moments()
    for _ in range(cfg.fine_steps):
        _loss(stack, st, stack.subsample(model_rngs, cfg.fine_model_points), cfg, *extra)
        st.adam(cfg.lr * 0.5)
    with torch.no_grad():
        rot = _rotation(st, cfg)
    running = [b for b in range(len(pts_list)) if b not in done]
    jobs = [(b, torch.nonzero(st.owner == b).ravel().tolist()) for b in running]
    done.update(zip(running, finish(jobs, rot, cfg.coarse_steps + cfg.fine_steps), strict=True))
    return [done[b] for b in range(len(pts_list))]


def fit_shape(
    model: ShapeModel, cloud: np.ndarray, up: np.ndarray | None = None, **overrides: object
) -> ShapeFit:
    """One-call convenience: ``fit_shape(model, cloud, mode="upright", up=[0, 0, 1])``."""
    return ShapeFitter(model, replace(FitConfig(), **overrides)).fit(cloud, up)  # type: ignore[arg-type]
