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
* coarse-to-fine: few points while many starts are alive, more for the survivors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree

from .model import ShapeModel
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
    lr: float = 0.02
    # The paper's beta (object-size term) is 1e-2; measured on held-out mugs it shrinks the
    # completed shape (5.4 mm Chamfer vs 2.9 mm at 3e-4), so we keep it only as a weak guard.
    size_weight: float = 3e-4
    latent_prior: float = 1e-4  # weight of mean(z²) with z the latent in standard deviations
    max_tilt_deg: float = 10.0  # upright mode: tilt allowed away from the up axis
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


class _Starts:
    """Per-start parameters and Adam state, prunable by index."""

    def __init__(self, params: dict[str, torch.Tensor], fixed: torch.Tensor):
        self.params = params
        self.fixed = fixed  # (S, 3, 3) initial rotation R_init
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.step = 0

    def keep(self, idx: torch.Tensor) -> None:
        for d in (self.params, self.m, self.v):
            for k in d:
                d[k] = d[k][idx].detach().clone()
        self.fixed = self.fixed[idx]
        for p in self.params.values():
            p.requires_grad_(True)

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


class ShapeFitter:
    """Fits one category model to clouds. Holds the model's tensors so repeated fits are cheap."""

    def __init__(self, model: ShapeModel, config: FitConfig = FitConfig()):
        self.model = model
        self.config = config
        n = model.num_points
        self._canon = torch.as_tensor(model.canonical_points + model.pca_mean.reshape(n, 3))
        self._std = torch.as_tensor(np.sqrt(np.maximum(model.explained_variance, 1e-12)))
        self._comp = torch.as_tensor(model.pca_components.reshape(-1, n, 3))  # (L, N, 3)

    # --- the deformable model -------------------------------------------------------------
    def _rotation(self, st: _Starts, up_base: torch.Tensor | None) -> torch.Tensor:
        p = st.params
        if "theta" in p:  # upright: base (model up -> cloud up) · small tilt · yaw
            assert up_base is not None
            tilt = np.deg2rad(self.config.max_tilt_deg) * torch.tanh(p["tilt"])
            return up_base @ _rot_xy(tilt[:, 0], tilt[:, 1]) @ _rot_z(p["theta"])
        return gram_schmidt(p["r6"]) @ st.fixed

    def _points(self, st: _Starts, idx: torch.Tensor, up_base: torch.Tensor | None) -> torch.Tensor:
        """Model points at canonical indices idx for every start: (S, M, 3)."""
        p = st.params
        shape = self._canon[idx] + torch.einsum(
            "sl,lmc->smc", p["z"] * self._std, self._comp[:, idx]
        )
        rot = self._rotation(st, up_base)
        return (shape * p["scale"][:, None, :]) @ rot.transpose(1, 2) + p["t"][:, None, :]

    def _loss(
        self, st: _Starts, obs: torch.Tensor, idx: torch.Tensor, up_base: torch.Tensor | None
    ) -> torch.Tensor:
        """Per-start objective (S,) on the observed points obs — (K, 3) shared, or (S, K, 3) one
        set per start as in ``fit_many`` — and the model point indices idx."""
        x = self._points(st, idx, up_base)  # (S, M, 3)
        obs = obs if obs.dim() == 3 else obs[None].expand(x.shape[0], -1, -1)  # (S, K, 3)
        with torch.no_grad():  # nearest model point per observed point; no gradient needed
            o32, x32 = obs.float(), x.float()  # float32 search: ~2x faster, same neighbours
            # |x|² - 2 o·x in one fused batched matmul; |obs|² is constant per row, left out
            d2 = torch.baddbmm(
                x32.square().sum(-1)[:, None, :], o32, x32.transpose(1, 2), alpha=-2.0
            )
            nn = d2.argmin(-1)  # (S, K)
        matched = torch.gather(x, 1, nn[..., None].expand(-1, -1, 3))  # (S, K, 3)
        fit = (matched - obs).square().sum(-1).mean(-1)
        size = x.square().sum(-1).amax(-1)
        prior = st.params["z"].square().mean(-1)
        return fit + self.config.size_weight * size + self.config.latent_prior * prior

    # --- starts -----------------------------------------------------------------------------
    def _init_starts(
        self, cloud: np.ndarray, up: np.ndarray | None, rng: np.random.Generator
    ) -> tuple[_Starts, torch.Tensor | None]:
        cfg = self.config
        s = cfg.num_starts
        lat = self.model.num_components
        common = {
            "z": torch.zeros(s, lat, dtype=torch.float64),
            "scale": torch.ones(s, 3, dtype=torch.float64),
            "t": torch.zeros(s, 3, dtype=torch.float64),
        }
        if cfg.mode == "upright":
            if up is None:
                raise ValueError("upright mode needs the up direction (support-plane normal)")
            base = torch.as_tensor(align_vectors(self.model.up_axis, up))
            theta = torch.as_tensor(np.arange(s) * (2 * np.pi / s) + rng.uniform(0, 2 * np.pi / s))
            params = {**common, "theta": theta, "tilt": torch.zeros(s, 2, dtype=torch.float64)}
            st = _Starts(params, torch.eye(3, dtype=torch.float64).expand(s, 3, 3).clone())
        else:
            init = self._initial_rotations(cloud, up, s, rng)
            r6 = torch.eye(3, dtype=torch.float64)[:2].expand(s, 2, 3).clone()
            st = _Starts({**common, "r6": r6}, torch.as_tensor(init))
            base = None
        for p in st.params.values():
            p.requires_grad_(True)
        return st, base

    def _start_from(
        self, st: _Starts, fit: ShapeFit, centre: np.ndarray, up_base: torch.Tensor | None
    ) -> None:
        """Set the (single) start to an earlier fit's parameters."""
        with torch.no_grad():
            st.params["z"][:] = torch.as_tensor(fit.latent) / self._std
            st.params["scale"][:] = torch.as_tensor(fit.scale)
            st.params["t"][:] = torch.as_tensor(fit.pose[:3, 3] - centre)
            rot = torch.as_tensor(fit.pose[:3, :3])
            if "theta" in st.params:  # upright: the yaw of base^T R (the small tilt restarts at 0)
                assert up_base is not None
                m = up_base.T @ rot
                st.params["theta"][:] = torch.atan2(m[1, 0], m[0, 0])
                st.params["tilt"][:] = 0.0
            else:
                st.fixed = rot[None].expand(len(st.fixed), 3, 3).clone()
                st.params["r6"][:] = torch.eye(3, dtype=torch.float64)[:2]

    def _initial_rotations(
        self, cloud: np.ndarray, up: np.ndarray | None, s: int, rng: np.random.Generator
    ) -> np.ndarray:
        """so3: the 24 axis permutations between model and cloud principal frames (then random);
        hemisphere: random rotations that keep the model's up axis in the upper hemisphere."""
        model_frame = principal_frame(self.model.canonical_points)
        if self.config.mode == "so3":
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
        self, cloud: np.ndarray, up: np.ndarray | None = None, config: FitConfig | None = None
    ) -> ShapeFit:
        """Fit the model to ``cloud`` (K, 3) metres. ``up``: the support-plane normal in the
        cloud's frame (needed for upright mode, used by hemisphere mode)."""
        return self.fit_many([cloud], up, config)[0]

    def fit_many(
        self,
        clouds: list[np.ndarray],
        up: np.ndarray | None = None,
        config: FitConfig | None = None,
        init: list[ShapeFit] | None = None,
    ) -> list[ShapeFit]:
        """Fit several objects at once (same up direction): their starts share every step, which
        on a CPU costs little more than one fit (each step is mostly dispatch overhead).

        ``init`` (one earlier fit of this model per cloud, e.g. a quick naming fit) refines
        those instead of searching: one start per object, from its pose, scale and latent."""
        cfg = config or self.config
        if init is not None:
            if len(init) != len(clouds):
                raise ValueError(f"init has {len(init)} fits for {len(clouds)} clouds")
            cfg = replace(cfg, starts=1, survivors=1)
        if cfg.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {cfg.mode!r}")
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
        fitter = self if cfg is self.config else replace_config(self, cfg)
        model_rng = np.random.default_rng(
            [cfg.seed, 1]
        )  # the same model subsamples whatever the batch
        n = self.model.num_points
        parts, obs_parts, owners = [], [], []
        up_base = None
        for b, pts in enumerate(pts_list):
            rng = np.random.default_rng(cfg.seed)  # per object: a batched fit equals a single one
            st_b, up_base = fitter._init_starts(pts, up, rng)
            if init is not None:
                fitter._start_from(st_b, init[b], centres[b], up_base)
            k = cfg.observed_points
            pick = rng.choice(len(pts), k, replace=len(pts) < k) if len(pts) != k else np.arange(k)
            parts.append(st_b)
            obs_parts.append(torch.as_tensor(pts[pick])[None].expand(len(st_b.fixed), -1, -1))
            owners.append(torch.full((len(st_b.fixed),), b, dtype=torch.long))
        st = _Starts(
            {key: torch.cat([p.params[key].detach() for p in parts]) for key in parts[0].params},
            torch.cat([p.fixed for p in parts]),
        )
        for p_ in st.params.values():
            p_.requires_grad_(True)
        obs = torch.cat(obs_parts)  # (S_total, K, 3)
        owner = torch.cat(owners)

        def subsample(count: int) -> torch.Tensor:
            return torch.as_tensor(model_rng.choice(n, min(count, n), replace=False))

        def prune(loss: torch.Tensor, keep_per_object: int) -> None:
            nonlocal obs, owner
            keep = []
            for b in range(len(pts_list)):
                mine = torch.nonzero(owner == b).ravel()
                keep.append(mine[torch.argsort(loss.detach()[mine])[:keep_per_object]])
            idx = torch.cat(keep)
            st.keep(idx)
            obs, owner = obs[idx], owner[idx]

        # coarse stage: successive halving down to `survivors` per object
        starts = cfg.num_starts
        halvings = max(0, int(np.ceil(np.log2(max(1, starts / max(1, cfg.survivors))))))
        prune_at = {int(cfg.coarse_steps * (i + 1) / (halvings + 1)) for i in range(halvings)}
        alive = starts
        for step in range(1, cfg.coarse_steps + 1):
            loss = fitter._loss(st, obs, subsample(cfg.coarse_model_points), up_base)
            loss.sum().backward()
            st.adam(cfg.lr)
            if step in prune_at:
                alive = max(cfg.survivors, (alive + 1) // 2)
                prune(loss, alive)
        if alive > cfg.survivors:
            with torch.no_grad():
                loss = fitter._loss(st, obs, subsample(cfg.coarse_model_points), up_base)
            prune(loss, cfg.survivors)
        # fine stage: more model points, smaller steps
        st.reset_moments()
        for _ in range(cfg.fine_steps):
            fitter._loss(st, obs, subsample(cfg.fine_model_points), up_base).sum().backward()
            st.adam(cfg.lr * 0.5)
        # per object, choose the survivor by the objective on all points
        with torch.no_grad():
            full = fitter._points(st, torch.arange(n), up_base).numpy()  # (S, N, 3)
            rot = fitter._rotation(st, up_base).numpy()
        z_all = st.params["z"].detach()
        results = []
        for b, pts in enumerate(pts_list):
            mine = torch.nonzero(owner == b).ravel().tolist()
            scored = []
            for s_i in mine:
                d, _ = cKDTree(full[s_i]).query(pts)
                z = z_all[s_i].numpy()
                scored.append(
                    (
                        float(
                            np.mean(d**2)
                            + cfg.size_weight * np.max((full[s_i] ** 2).sum(1))
                            + cfg.latent_prior * np.mean(z**2)
                        ),
                        s_i,
                        float(d.mean()),
                    )
                )
            loss_b, best, mean_d = min(scored)
            pose = np.eye(4)
            pose[:3, :3] = rot[best]
            pose[:3, 3] = st.params["t"][best].detach().numpy() + centres[b]
            completed = full[best] + centres[b]
            results.append(
                ShapeFit(
                    pose=pose,
                    scale=st.params["scale"][best].detach().numpy().copy(),
                    latent=(z_all[best] * self._std).numpy().copy(),
                    loss=loss_b,
                    observed_chamfer_m=mean_d,
                    completed=completed,
                    vertices=completed[: self.model.num_vertices],
                    faces=self.model.faces,
                    seconds=(time.perf_counter() - started) / len(pts_list),
                    model_name=self.model.category,
                    mode=cfg.mode,
                )
            )
        return results


def replace_config(fitter: ShapeFitter, config: FitConfig) -> ShapeFitter:
    """A fitter sharing ``fitter``'s model tensors with another config."""
    other = object.__new__(ShapeFitter)
    other.__dict__.update(fitter.__dict__)
    other.config = config
    return other


def fit_shape(
    model: ShapeModel, cloud: np.ndarray, up: np.ndarray | None = None, **overrides: object
) -> ShapeFit:
    """One-call convenience: ``fit_shape(model, cloud, mode="upright", up=[0, 0, 1])``."""
    return ShapeFitter(model, replace(FitConfig(), **overrides)).fit(cloud, up)  # type: ignore[arg-type]
