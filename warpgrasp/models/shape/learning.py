"""Warp learning (METHOD.md §1): a category shape model from K roughly aligned example meshes.

Sample a cloud per mesh, pick the canonical instance, warp the canonical points onto every
instance with CPD, and fit PCA to the flattened displacements.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from .cpd import CPDSource, register_nonrigid
from .model import ShapeModel, file_sha256

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf")
Progress = Callable[[int, int, str], None]  # (done, total, stage)


@dataclass(frozen=True)
class LearnConfig:
    """Parameters of warp learning; defaults are the ones the bundled models use."""

    num_components: int = 8
    alpha: float = 0.01  # CPD smoothness (the paper's models: 0.01)
    beta: float | None = None  # CPD kernel width, metres; None: 0.35 x median bounding-box diagonal
    canonical: str = "approx"  # "approx" | "exhaustive" | an index as a string
    cloud_points: int = 2000  # points sampled per training mesh
    canonical_samples: int = 10000  # surface samples appended after the canonical vertices
    cpd_points: int = (
        1500  # canonical subsample CPD is run on (the field is then evaluated everywhere)
    )
    selection_points: int = 500  # cloud size for the K·(K−1) exhaustive CPD runs
    cpd_iterations: int = 100
    # canonical mesh edges longer than this fraction of its diagonal are split: a warped mesh
    # can only bend at its vertices (a CAD box of 8 corners cannot follow a learned deformation)
    max_edge_fraction: float = 1.0 / 12.0
    seed: int = 0


def auto_beta(extents: Sequence[np.ndarray]) -> float:
    """CPD kernel width for a category: 0.35 x the median bounding-box diagonal. About a third
    of the object lets a mug's handle move apart from its body; pycpd's default of 2 (metres!)
    allows only near-affine warps of a 10 cm object."""
    return round(0.35 * float(np.median([np.linalg.norm(e) for e in extents])), 4)


def subdivide_long_edges(mesh: trimesh.Trimesh, max_edge_fraction: float) -> trimesh.Trimesh:
    """The mesh with no edge longer than ``max_edge_fraction`` x its bounding-box diagonal."""
    max_edge = max_edge_fraction * float(np.linalg.norm(mesh.extents))
    if len(mesh.edges_unique) == 0 or mesh.edges_unique_length.max() <= max_edge:
        return mesh
    verts, faces = trimesh.remesh.subdivide_to_size(
        mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=10
    )
    out = trimesh.Trimesh(verts, faces)
    out.merge_vertices()
    return out


def load_meshes(
    folder: str | Path, centre: str = "bbox"
) -> tuple[list[trimesh.Trimesh], list[Path]]:
    """All meshes in ``folder`` sorted by name, as single Trimesh objects.

    centre: "bbox" moves each mesh's bounding-box centre to the origin; "none" keeps it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"mesh folder not found: {folder}")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if len(paths) < 2:
        raise ValueError(
            f"{folder}: need at least 2 meshes ({', '.join(MESH_SUFFIXES)}), found {len(paths)}"
        )
    meshes = []
    for p in paths:
        loaded = trimesh.load(p, force="mesh")
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise ValueError(f"{p}: not a triangle mesh")
        if centre == "bbox":
            loaded.apply_translation(-loaded.bounds.mean(0))
        elif centre != "none":
            raise ValueError(f"centre must be 'bbox' or 'none', got {centre!r}")
        meshes.append(loaded)
    return meshes, paths


def principal_components(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of the rows of ``x`` (K, D): the mean (D,), the first ``n`` components (n, D) and
    their variances (n,). An exact SVD, each component's sign fixed so that its largest entry
    is positive: what scikit-learn's ``PCA(svd_solver="full")`` returns (checked against it in
    the tests), without a dependency that served this one call."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or not 1 <= n <= min(x.shape):
        raise ValueError(f"principal_components: need 1 <= n <= min{x.shape}, got n={n}")
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    largest = np.abs(vt).argmax(1)
    vt = vt * np.sign(vt[np.arange(len(vt)), largest])[:, None]
    variance = s**2 / max(len(x) - 1, 1)
    return mean, vt[:n], variance[:n]


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """``count`` points spread evenly over the surface (count, 3).

    trimesh's even sampler rejects points that fall too close together and can return fewer than
    asked; we ask for more and top up with plain area-weighted samples so the count is exact.
    """
    quiet = logging.getLogger("trimesh")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # it logs "only got N/M samples", which we handle below
    try:
        pts = np.asarray(trimesh.sample.sample_surface_even(mesh, int(count * 1.3), seed=seed)[0])
    finally:
        quiet.setLevel(level)
    if len(pts) < count:
        extra = np.asarray(trimesh.sample.sample_surface(mesh, count - len(pts), seed=seed + 1)[0])
        pts = np.vstack([pts, extra])
    rng = np.random.default_rng(seed)
    return pts[rng.choice(len(pts), count, replace=False)]


def one_sided_chamfer(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over target points of the squared distance to the nearest source point.

    source (..., M, 3), target (..., N, 3) -> (...)
    """
    return torch.cdist(target, source).square().amin(-1).mean(-1)


def select_canonical(
    clouds: Sequence[np.ndarray], method: str, config: LearnConfig, progress: Progress | None = None
) -> tuple[int, np.ndarray]:
    """Index of the canonical instance and the cost matrix C (K, K) it minimises (row sums)."""
    k = len(clouds)
    if method not in ("approx", "exhaustive"):
        idx = int(method)
        if not 0 <= idx < k:
            raise ValueError(f"canonical index {idx} out of range 0..{k - 1}")
        return idx, np.zeros((k, k))
    rng = np.random.default_rng(config.seed)
    small = [
        c[rng.choice(len(c), min(config.selection_points, len(c)), replace=False)] for c in clouds
    ]
    cost = np.zeros((k, k))
    if method == "approx":
        pts = torch.as_tensor(np.stack(small))  # (K, P, 3)
        for i in range(k):
            cost[i] = one_sided_chamfer(pts[i][None], pts).numpy()
    else:
        done = 0
        beta = config.beta or auto_beta([np.ptp(c, axis=0) for c in clouds])
        for i in range(k):
            src = CPDSource.prepare(small[i], beta, rank=None)
            for j in range(k):
                if i == j:
                    continue
                warped = register_nonrigid(
                    src,
                    small[j],
                    alpha=config.alpha,
                    beta=beta,
                    max_iterations=config.cpd_iterations,
                ).warped
                cost[i, j] = float(
                    one_sided_chamfer(torch.as_tensor(warped), torch.as_tensor(small[j]))
                )
                done += 1
                if progress:
                    progress(done, k * (k - 1), "canonical selection (CPD)")
    np.fill_diagonal(cost, 0.0)
    return int(np.argmin(cost.sum(1))), cost


def learn_shape_model(
    meshes: Sequence[trimesh.Trimesh],
    category: str,
    config: LearnConfig = LearnConfig(),
    source_files: Sequence[Path] = (),
    progress: Progress | None = None,
) -> ShapeModel:
    """Algorithm 1: learn a :class:`ShapeModel` from aligned meshes (metres, z up)."""
    k = len(meshes)
    if k < 2:
        raise ValueError(f"need at least 2 meshes, got {k}")
    if not 1 <= config.num_components <= k:
        raise ValueError(f"num_components={config.num_components} must be in 1..{k} for {k} meshes")
    started = time.perf_counter()
    if config.beta is None:
        config = replace(config, beta=auto_beta([m.extents for m in meshes]))
    clouds = [
        sample_surface(m, config.cloud_points, seed=config.seed + i) for i, m in enumerate(meshes)
    ]
    c_idx, _ = select_canonical(clouds, config.canonical, config, progress)
    canon_mesh = subdivide_long_edges(meshes[c_idx], config.max_edge_fraction)
    samples = sample_surface(canon_mesh, config.canonical_samples, seed=config.seed)
    canon = np.vstack([canon_mesh.vertices, samples])  # (N, 3), vertices first
    rng = np.random.default_rng(config.seed)
    sub = canon[rng.choice(len(canon), min(config.cpd_points, len(canon)), replace=False)]
    assert config.beta is not None
    source = CPDSource.prepare(sub, config.beta)  # kernel + eigendecomposition, once for all K
    displacements = np.zeros((k, canon.size))
    for i, cloud in enumerate(clouds):
        if i != c_idx:
            fit = register_nonrigid(
                source,
                cloud,
                alpha=config.alpha,
                beta=config.beta,
                max_iterations=config.cpd_iterations,
            )
            displacements[i] = fit.displacement_at(canon).ravel()
        if progress:
            progress(i + 1, k, "warping canonical to instances (CPD)")
    pca_mean, pca_components, pca_variance = principal_components(
        displacements, config.num_components
    )
    meta = {
        "category": category,
        "units": "m",
        "up_axis": [0.0, 0.0, 1.0],
        "alpha": config.alpha,
        "beta": config.beta,
        "canonical_selection": config.canonical,
        "canonical_index": c_idx,
        "num_training_meshes": k,
        "source_sha256": [file_sha256(p) for p in source_files],
        "learn_seconds": round(time.perf_counter() - started, 2),
        "source": "warpgrasp learn",
    }
    return ShapeModel(
        canonical_points=canon,
        num_vertices=len(canon_mesh.vertices),
        faces=np.asarray(canon_mesh.faces, dtype=np.int64),
        pca_mean=pca_mean,
        pca_components=pca_components,
        explained_variance=pca_variance,
        metadata=meta,
    )
