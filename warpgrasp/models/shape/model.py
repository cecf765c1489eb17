"""The category shape model and its file format.

A model is a canonical point cloud whose first ``num_vertices`` points are the canonical
mesh's vertices, plus a PCA basis of displacements of those points. Any latent vector gives a
new instance ``canon + (mean + latent @ components).reshape(-1, 3)``; its first
``num_vertices`` points with the canonical faces are that instance's mesh.

Files are ``.npz`` read with ``allow_pickle=False`` and a JSON metadata string, so a model
from a stranger can never run code.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
_REQUIRED = ("canonical_points", "mesh_faces", "pca_mean", "pca_components", "explained_variance")


class ShapeModelError(ValueError):
    """A shape model file or array that is malformed; the message says what is wrong."""


@dataclass(frozen=True)
class ShapeModel:
    """A category shape model (METHOD.md §1). Units are metres, the canonical frame is centred."""

    canonical_points: np.ndarray  # (N, 3) float32, mesh vertices first
    num_vertices: int  # |V|
    faces: np.ndarray  # (F, 3) int64 indices into the first |V| points
    pca_mean: np.ndarray  # (3N,) float32
    pca_components: np.ndarray  # (L, 3N) float32, rows orthonormal
    explained_variance: np.ndarray  # (L,) float32, variance of each latent coordinate
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate_arrays(
            self.canonical_points,
            self.num_vertices,
            self.faces,
            self.pca_mean,
            self.pca_components,
            self.explained_variance,
        )

    @property
    def category(self) -> str:
        return str(self.metadata.get("category", "unknown"))

    @property
    def num_points(self) -> int:
        return int(self.canonical_points.shape[0])

    @property
    def num_components(self) -> int:
        return int(self.pca_components.shape[0])

    @property
    def up_axis(self) -> np.ndarray:
        """The canonical up direction (unit 3-vector); +z unless the file says otherwise."""
        up = np.asarray(self.metadata.get("up_axis", [0.0, 0.0, 1.0]), dtype=np.float64)
        return up / np.linalg.norm(up)

    def instance_points(self, latent: np.ndarray | None = None) -> np.ndarray:
        """All N canonical points deformed by ``latent`` (L,), in the canonical frame: (N, 3)."""
        flat = self.pca_mean.astype(np.float64)
        if latent is not None:
            latent = np.asarray(latent, dtype=np.float64)
            if latent.shape != (self.num_components,):
                raise ShapeModelError(
                    f"latent has shape {latent.shape}, expected ({self.num_components},)"
                )
            flat = flat + latent @ self.pca_components
        return self.canonical_points + flat.reshape(-1, 3)

    def instance_mesh(self, latent: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The deformed mesh ``(vertices (V, 3), faces (F, 3))`` in the canonical frame."""
        return self.instance_points(latent)[: self.num_vertices], self.faces

    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` (``.npz``, compressed); returns the path written."""
        path = Path(path)
        meta = dict(self.metadata)
        meta["format_version"] = FORMAT_VERSION
        meta.setdefault("units", "m")
        meta["num_components"] = self.num_components
        tmp = path.with_name(path.name + ".partial")
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                canonical_points=self.canonical_points.astype(np.float32),
                num_vertices=np.array(self.num_vertices, dtype=np.int64),
                mesh_faces=self.faces.astype(np.int32),
                pca_mean=self.pca_mean.astype(np.float32),
                pca_components=self.pca_components.astype(np.float32),
                explained_variance=self.explained_variance.astype(np.float32),
                metadata=np.array(json.dumps(meta, sort_keys=True)),
            )
        tmp.replace(path)  # never leave a half-written model under the real name
        return path


def yaw_symmetry(model: ShapeModel, tolerance: float = 2.0, max_points: int = 1500) -> int:
    """How the model's shapes repeat under yaw about its up axis: 0 when every yaw maps them
    onto themselves (a can, a bowl), n for an n-fold symmetry (2: a tray turned half a turn),
    1 for none (a mug's handle). Upright fits need one yaw start per distinct yaw, so a can
    needs one start where a mug needs a dozen.

    A yaw counts as mapping a shape onto itself when the 99th percentile of the rotated points'
    distances to the unrotated ones is under ``tolerance`` times that of the points' own
    spacing (distance to the next point), about the axis through the centroid; the mean shape
    and the ±2 sigma instance of each of the first three components must all pass. A high
    percentile, not the mean: a handle is a few percent of a mug's points (measured: the mean
    rotated distance of the paper's mug model is 1.25-1.5 spacings, its 99th percentile
    3.4-4.6; round shapes 0.9-1.1, a box turned half a turn 1.6)."""
    from scipy.spatial import cKDTree

    up = model.up_axis
    skew = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])
    step = max(1, model.num_points // max_points)
    comps = model.pca_components.reshape(model.num_components, -1, 3)[:3, ::step]
    base = model.instance_points()[::step]
    sigma = np.sqrt(np.maximum(model.explained_variance[:3], 0.0))
    shapes = [base] + [base + k * s * c for s, c in zip(sigma, comps, strict=True) for k in (2, -2)]
    trees = [cKDTree(pts) for pts in shapes]  # each shape's tree and spacing, once for all yaws
    spacings = [
        np.percentile(t.query(pts, k=2)[0][:, 1], 99) for t, pts in zip(trees, shapes, strict=True)
    ]

    def keeps(deg: float) -> bool:
        a = np.radians(deg)
        rot = np.eye(3) + np.sin(a) * skew + (1 - np.cos(a)) * skew @ skew
        for pts, tree, spacing in zip(shapes, trees, spacings, strict=True):
            centre = pts.mean(0)
            moved = (pts - centre) @ rot.T + centre
            if np.percentile(tree.query(moved)[0], 99) > tolerance * spacing:
                return False
        return True

    if all(keeps(d) for d in (30.0, 60.0, 90.0, 180.0)):
        return 0
    for n in (4, 2):
        if all(keeps(360.0 * k / n) for k in range(1, n)):
            return n
    return 1


def validate_arrays(
    canonical_points: np.ndarray,
    num_vertices: int,
    faces: np.ndarray,
    pca_mean: np.ndarray,
    pca_components: np.ndarray,
    explained_variance: np.ndarray,
) -> None:
    """Raise :class:`ShapeModelError` naming the first array whose shape, dtype or values are off."""

    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ShapeModelError(msg)

    cp = canonical_points
    need(
        isinstance(cp, np.ndarray) and cp.ndim == 2 and cp.shape[1] == 3,
        f"canonical_points must be (N, 3), got {getattr(cp, 'shape', type(cp))}",
    )
    need(np.issubdtype(cp.dtype, np.floating), f"canonical_points must be float, got {cp.dtype}")
    n = cp.shape[0]
    need(n >= 4, f"canonical_points has {n} points, need at least 4")
    need(bool(np.isfinite(cp).all()), "canonical_points contains NaN or inf")
    need(0 < int(num_vertices) <= n, f"num_vertices={num_vertices} must be in 1..{n}")
    need(faces.ndim == 2 and faces.shape[1] == 3, f"mesh_faces must be (F, 3), got {faces.shape}")
    need(np.issubdtype(faces.dtype, np.integer), f"mesh_faces must be integer, got {faces.dtype}")
    if faces.size:
        need(
            int(faces.min()) >= 0 and int(faces.max()) < int(num_vertices),
            f"mesh_faces index out of range 0..{int(num_vertices) - 1}",
        )
    need(pca_mean.shape == (3 * n,), f"pca_mean must be ({3 * n},), got {pca_mean.shape}")
    need(
        pca_components.ndim == 2 and pca_components.shape[1] == 3 * n,
        f"pca_components must be (L, {3 * n}), got {pca_components.shape}",
    )
    lat = pca_components.shape[0]
    need(lat >= 1, "pca_components has no components")
    need(
        explained_variance.shape == (lat,),
        f"explained_variance must be ({lat},), got {explained_variance.shape}",
    )
    for name, arr in (
        ("pca_mean", pca_mean),
        ("pca_components", pca_components),
        ("explained_variance", explained_variance),
    ):
        need(np.issubdtype(arr.dtype, np.floating), f"{name} must be float, got {arr.dtype}")
        need(bool(np.isfinite(arr).all()), f"{name} contains NaN or inf")
    need(bool((explained_variance >= 0).all()), "explained_variance must be non-negative")


def load_shape_model(path: str | Path) -> ShapeModel:
    """Read a model file (ours, or the paper's converted ``paper_models/*.npz``).

    Raises :class:`ShapeModelError` for a missing, truncated or malformed file.
    """
    path = Path(path)
    if not path.is_file():
        raise ShapeModelError(f"shape model file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise ShapeModelError(f"{path}: not a readable .npz shape model ({exc})") from exc
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise ShapeModelError(f"{path}: missing arrays {missing}")
    meta: dict[str, Any] = {}
    if "metadata" in arrays:
        try:
            meta = json.loads(str(arrays["metadata"]))
        except json.JSONDecodeError as exc:
            raise ShapeModelError(f"{path}: metadata is not valid JSON ({exc})") from exc
        if int(meta.get("format_version", FORMAT_VERSION)) > FORMAT_VERSION:
            raise ShapeModelError(
                f"{path}: format_version {meta['format_version']} is newer than this warpgrasp "
                f"reads ({FORMAT_VERSION}); upgrade warpgrasp"
            )
    if "num_vertices" in arrays:
        num_vertices = int(arrays["num_vertices"])
    elif "mesh_vertices" in arrays:  # the paper's converted models
        num_vertices = int(arrays["mesh_vertices"].shape[0])
        meta.setdefault("source", "paper")
    else:
        raise ShapeModelError(f"{path}: needs num_vertices or mesh_vertices")
    for name in ("mesh_faces", "num_vertices"):
        if name in arrays and not np.issubdtype(arrays[name].dtype, np.integer):
            raise ShapeModelError(f"{path}: {name} must be integer, got {arrays[name].dtype}")
    meta.setdefault("category", path.stem)
    meta.setdefault("up_axis", [0.0, 0.0, 1.0])
    try:
        return ShapeModel(
            canonical_points=arrays["canonical_points"].astype(np.float64),
            num_vertices=num_vertices,
            faces=arrays["mesh_faces"].astype(np.int64),
            pca_mean=arrays["pca_mean"].astype(np.float64),
            pca_components=arrays["pca_components"].astype(np.float64),
            explained_variance=arrays["explained_variance"].astype(np.float64),
            metadata=meta,
        )
    except ShapeModelError as exc:
        raise ShapeModelError(f"{path}: {exc}") from exc


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file (recorded in model metadata for the meshes a model was learned from)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
