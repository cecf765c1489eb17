"""Non-rigid Coherent Point Drift (Myronenko & Song, 2010) in torch, with a low-rank kernel.

Why our own and not pycpd or probreg: warp learning registers the *same* canonical cloud to
every instance, so the Gaussian kernel of the source and its eigen-decomposition are computed
once and reused (``CPDSource``); with a rank-k kernel every M-step is an O(M·k²) Woodbury solve
instead of pycpd's dense O(M³) one. Measured in ``bench/cpd.py`` (docs/BENCHMARKS.md): same
warped clouds as pycpd to well under a millimetre, many times faster. CPD's displacement field
``v(x) = Σ_j G(x, y_j) w_j`` is defined everywhere, so a field fitted on a subsample of the
source is evaluated exactly at every canonical point (``CPDResult.displacement_at``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

_DTYPE = torch.float64


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a_i - b_j|² by one matrix product; (A, 3), (B, 3) -> (A, B). About 1.4x faster than
    ``cdist(...).square()`` on the CPU for CPD-sized clouds (measured on 1,500 x 2,000)."""
    return (a.square().sum(1)[:, None] + b.square().sum(1)[None, :] - 2.0 * a @ b.T).clamp_min_(0.0)


def gaussian_kernel(a: torch.Tensor, b: torch.Tensor, beta: float) -> torch.Tensor:
    """G_ij = exp(-|a_i - b_j|² / (2 beta²)); (A, 3), (B, 3) -> (A, B)."""
    return torch.exp(squared_distances(a, b) * (-0.5 / (beta * beta)))


@dataclass
class CPDSource:
    """A source cloud prepared for registration: its kernel, optionally in rank-k form."""

    points: torch.Tensor  # (M, 3)
    beta: float
    eigvecs: torch.Tensor | None  # (M, k) or None for the full kernel
    eigvals: torch.Tensor | None  # (k,)
    kernel: torch.Tensor | None  # (M, M) when full rank

    @classmethod
    def prepare(cls, points: np.ndarray, beta: float, rank: int | None = 150) -> CPDSource:
        y = torch.as_tensor(np.asarray(points), dtype=_DTYPE)
        g = gaussian_kernel(y, y, beta)
        if rank is None or rank >= y.shape[0]:
            return cls(y, beta, None, None, g)
        vals, vecs = torch.linalg.eigh(g)  # ascending
        return cls(y, beta, vecs[:, -rank:].contiguous(), vals[-rank:].clamp_min(1e-12), None)

    def apply_kernel(self, w: torch.Tensor) -> torch.Tensor:
        """G @ w for coefficients w (M, 3)."""
        if self.kernel is not None:
            return self.kernel @ w
        assert self.eigvecs is not None and self.eigvals is not None
        return self.eigvecs @ (self.eigvals[:, None] * (self.eigvecs.T @ w))

    def solve(self, p1: torch.Tensor, rhs: torch.Tensor, reg: float) -> torch.Tensor:
        """Solve (diag(p1) G + reg I) W = rhs for W (M, 3)."""
        if self.kernel is not None:
            a = p1[:, None] * self.kernel
            a.diagonal().add_(reg)
            return torch.linalg.solve(a, rhs)
        assert self.eigvecs is not None and self.eigvals is not None
        q, s = self.eigvecs, self.eigvals
        dpq = p1[:, None] * q  # (M, k)
        inner = torch.diag(reg / s) + q.T @ dpq  # (k, k)
        return (rhs - dpq @ torch.linalg.solve(inner, q.T @ rhs)) / reg


@dataclass
class CPDResult:
    warped: np.ndarray  # (M, 3) source points after the warp
    coefficients: np.ndarray  # (M, 3) W, so that displacement = G @ W
    sigma2: float
    iterations: int
    source: CPDSource

    def displacement_at(self, points: np.ndarray) -> np.ndarray:
        """The fitted displacement field evaluated at any points (P, 3) -> (P, 3)."""
        x = torch.as_tensor(np.asarray(points), dtype=_DTYPE)
        w = torch.as_tensor(self.coefficients, dtype=_DTYPE)
        out = torch.empty_like(x)
        for i in range(0, x.shape[0], 4096):  # bounded memory for large canonical clouds
            out[i : i + 4096] = (
                gaussian_kernel(x[i : i + 4096], self.source.points, self.source.beta) @ w
            )
        return out.numpy()


def register_nonrigid(
    source: CPDSource | np.ndarray,
    target: np.ndarray,
    alpha: float = 0.01,
    beta: float = 0.05,
    w: float = 0.0,
    max_iterations: int = 100,
    tolerance: float = 1e-4,
    rank: int | None = 150,
) -> CPDResult:
    """Warp ``source`` (M, 3) onto ``target`` (N, 3) with non-rigid CPD.

    alpha: smoothness weight (lambda in the paper; pycpd's ``alpha``); beta: kernel width in
    metres; w: outlier weight in [0, 1). Stops when sigma² changes by less than ``tolerance``
    relative. The same parameters give the same result as pycpd's DeformableRegistration.
    """
    if not isinstance(source, CPDSource):
        source = CPDSource.prepare(source, beta, rank)
    if not 0.0 <= w < 1.0:
        raise ValueError(f"outlier weight w must be in [0, 1), got {w}")
    x = torch.as_tensor(np.asarray(target), dtype=_DTYPE)
    y = source.points
    n, d = x.shape
    m = y.shape[0]
    coeff = torch.zeros_like(y)
    t = y.clone()
    sigma2 = float(squared_distances(y, x).sum() / (d * m * n))
    x_sq = x.square().sum(1)
    iterations = 0
    for step in range(1, max_iterations + 1):
        iterations = step
        # E-step: posterior of source m for target n, with a uniform outlier term.
        logp = squared_distances(t, x) * (-0.5 / sigma2)  # (M, N)
        c = (2.0 * math.pi * sigma2) ** (d / 2.0) * w / (1.0 - w) * m / n if w > 0 else 0.0
        p = torch.exp(logp)
        den = p.sum(0, keepdim=True) + c
        p = p / den.clamp_min(torch.finfo(_DTYPE).tiny)
        p1, pt1, px = p.sum(1), p.sum(0), p @ x
        # M-step: (diag(P1) G + alpha sigma² I) W = PX - diag(P1) Y.
        coeff = source.solve(p1, px - p1[:, None] * y, alpha * sigma2)
        t = y + source.apply_kernel(coeff)
        np_ = float(p1.sum())
        new_sigma2 = float((pt1 @ x_sq - 2.0 * (px * t).sum() + p1 @ t.square().sum(1)) / (np_ * d))
        new_sigma2 = max(new_sigma2, 1e-10)
        converged = abs(new_sigma2 - sigma2) <= tolerance * sigma2
        sigma2 = new_sigma2
        if converged:
            break
    if source.eigvecs is not None:
        # Keep only the part of W the rank-k kernel sees (Q Qᵀ W): the Nyström extension of the
        # low-rank field to new points is then G(x, Y) Q Qᵀ W, which equals Q S Qᵀ W on Y.
        coeff = source.eigvecs @ (source.eigvecs.T @ coeff)
    return CPDResult(t.numpy(), coeff.numpy(), sigma2, iterations, source)
