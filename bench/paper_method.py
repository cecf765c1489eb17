"""A faithful re-implementation of the paper's warp inference (METHOD.md §2), the baseline the
benchmarks compare against. Written from the method's description, not from the authors' code.

12 random starts, 100 Adam steps at lr 1e-2 on (latent, scale, translation, 6-D rotation), dense
distance matrices with autograd, canonical points subsampled to 1,000 per step, the start with
the lowest loss on all points kept. Upright mode is the paper's SE(2) variant (yaw only).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from warpgrasp.models.shape.model import ShapeModel
from warpgrasp.models.shape.rotations import align_vectors, gram_schmidt, random_rotations


def paper_fit(
    model: ShapeModel,
    cloud: np.ndarray,
    mode: str = "so3",
    up: np.ndarray | None = None,
    starts: int = 12,
    steps: int = 100,
    lr: float = 1e-2,
    beta: float = 1e-2,
    subsample: int = 1000,
    seed: int = 0,
) -> dict:
    """Returns {"completed": (N, 3) in the cloud's frame, "loss", "seconds"}."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    n = model.num_points
    canon = torch.as_tensor(
        model.canonical_points + model.pca_mean.reshape(n, 3), dtype=torch.float32
    )
    comp = torch.as_tensor(model.pca_components, dtype=torch.float32)  # (L, 3N)
    centre = cloud.mean(0)
    pcd = torch.as_tensor(cloud - centre, dtype=torch.float32)
    upv = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    base = torch.as_tensor(align_vectors(model.up_axis, upv), dtype=torch.float32)
    if mode == "upright":
        theta0 = torch.as_tensor(rng.uniform(0, 2 * np.pi, starts), dtype=torch.float32)
        r_init = None
    else:
        rots = []
        while len(rots) < starts:
            for r in random_rotations(4 * starts, rng):
                if mode == "so3" or (r @ model.up_axis) @ upv > 0:
                    rots.append(r)
        r_init = torch.as_tensor(np.stack(rots[:starts]), dtype=torch.float32)
    v = torch.zeros(starts, comp.shape[0], requires_grad=True)
    s = torch.ones(starts, 3, requires_grad=True)
    t = torch.zeros(starts, 3, requires_grad=True)
    if mode == "upright":
        theta = theta0.clone().requires_grad_(True)
        params = [v, s, t, theta]
    else:
        r6 = torch.eye(3)[:2].expand(starts, 2, 3).clone().requires_grad_(True)
        params = [v, s, t, r6]
    opt = torch.optim.Adam(params, lr=lr)

    def rotation() -> torch.Tensor:
        if mode == "upright":
            c, sn = torch.cos(theta), torch.sin(theta)
            z, o = torch.zeros_like(c), torch.ones_like(c)
            rz = torch.stack([c, -sn, z, sn, c, z, z, z, o], -1).reshape(-1, 3, 3)
            return base @ rz
        return gram_schmidt(r6) @ r_init

    def points(idx: torch.Tensor) -> torch.Tensor:
        cols = (idx[:, None] * 3 + torch.arange(3)).reshape(-1)
        deform = (v @ comp[:, cols]).reshape(starts, -1, 3)
        x = canon[idx][None] + deform
        return (x * s[:, None, :]) @ rotation().transpose(1, 2) + t[:, None, :]

    def loss_fn(x: torch.Tensor) -> torch.Tensor:
        d = torch.cdist(pcd[None].expand(starts, -1, -1), x).square()  # (S, K, M)
        return d.amin(-1).mean(-1) + beta * x.square().sum(-1).amax(-1)

    for _ in range(steps):
        idx = torch.randperm(n, generator=gen)[:subsample]
        opt.zero_grad()
        loss_fn(points(idx)).sum().backward()
        opt.step()
    with torch.no_grad():
        full = points(torch.arange(n))
        final = torch.stack(
            [loss_fn(full[i : i + 1].expand(starts, -1, -1))[0] for i in range(starts)]
        )
        best = int(torch.argmin(final))
    return {
        "completed": full[best].numpy().astype(np.float64) + centre,
        "loss": float(final[best]),
        "seconds": time.perf_counter() - t0,
    }
