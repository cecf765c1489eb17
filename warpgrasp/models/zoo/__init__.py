"""Bundled category models, learned by ``warpgrasp learn``'s own code from procedural meshes.

Rebuild them with ``make zoo`` (``python -m warpgrasp.models.zoo.build``).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from ..shape.model import ShapeModel, ShapeModelError, load_shape_model

ZOO_DIR = Path(__file__).resolve().parent


def available() -> list[str]:
    """Names of the bundled category models, sorted."""
    return sorted(p.stem for p in ZOO_DIR.glob("*.npz"))


@lru_cache(maxsize=32)
def _load_cached(path: str) -> ShapeModel:
    return load_shape_model(path)


def load_model(name_or_path: str | Path) -> ShapeModel:
    """A bundled category by name (``"mug"``) or any model file by path."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".npz" or path.exists():
        return _load_cached(str(path.resolve()))
    candidate = ZOO_DIR / f"{text}.npz"
    if not candidate.exists():
        raise ShapeModelError(
            f"no bundled shape model {text!r}; available: {', '.join(available()) or 'none'} "
            "(or pass a path to a model .npz)"
        )
    return _load_cached(str(candidate))
