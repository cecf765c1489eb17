"""The project's file format for what it records (grasp and placement demonstrations): named
arrays in one compressed npz plus a JSON ``metadata`` string, never a pickle; written under a
temporary name and renamed, so a half-written file never has the real name."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def write_arrays(
    path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]
) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as fh:
        named: dict[str, Any] = {
            **arrays,
            "metadata": np.array(json.dumps(dict(meta), sort_keys=True)),
        }
        np.savez_compressed(fh, **named)
    tmp.replace(path)
    return path


def read_arrays(
    path: str | Path,
    what: str,
    need: Iterable[str],
    meta_need: Iterable[str],
    version: int,
    error: type[ValueError],
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and the metadata of a file written by ``write_arrays``; ``error`` (naming
    the file and what is wrong) where it is missing, unreadable, lacks an array in ``need`` or a
    metadata key in ``meta_need``, or has another format_version."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise error(f"{what} file not found: {path}") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise error(f"{path}: not a readable {what} ({exc})") from None
    missing = [k for k in (*need, "metadata") if k not in arrays]
    if missing:
        raise error(f"{path}: missing {missing}")
    try:
        meta = json.loads(str(arrays.pop("metadata")))
    except json.JSONDecodeError as exc:
        raise error(f"{path}: metadata is not JSON ({exc})") from None
    if int(meta.get("format_version", 0)) != version:
        raise error(f"{path}: format_version {meta.get('format_version')} is not {version}")
    for k in meta_need:
        if k not in meta:
            raise error(f"{path}: metadata lacks {k}")
    return arrays, meta
