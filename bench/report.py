"""Shared by the benchmarks: the metric and the writer of docs/BENCHMARKS.md sections."""

from __future__ import annotations

import datetime as dt
import os
import platform
import re
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPORT = Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md"
SHARED_DATA = Path(
    os.environ.get("WARPGRASP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance in millimetres: the mean of the two mean nearest-neighbour
    distances (a->b and b->a), Euclidean, not squared."""
    return 500.0 * float(cKDTree(a).query(b)[0].mean() + cKDTree(b).query(a)[0].mean())


def machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), numpy {np.__version__}; "
        f"{dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}"
    )


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section between ``<!-- name -->`` markers in docs/BENCHMARKS.md."""
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    text = (
        REPORT.read_text()
        if REPORT.exists()
        else "# Benchmarks\n\nEvery figure here was measured by the script named in its section; rerun with `make bench`.\n"
    )
    block = f"<!-- {name} -->\n{body.strip()}\n<!-- /{name} -->"
    pattern = re.compile(rf"<!-- {re.escape(name)} -->.*?<!-- /{re.escape(name)} -->", re.S)
    text = (
        pattern.sub(lambda _: block, text)
        if pattern.search(text)
        else text.rstrip() + "\n\n" + block + "\n"
    )
    REPORT.write_text(text)


def contact_sheet(pictures: list, path: Path) -> None:
    """Pictures of one size side by side in one PNG (nothing written when there are none)."""
    from PIL import Image

    if not pictures:
        return
    w, h = pictures[0].size
    sheet = Image.new("RGB", (w * len(pictures), h))
    for i, p in enumerate(pictures):
        sheet.paste(p, (w * i, 0))
    sheet.save(path)


def table(header: list[str], rows: list[list[object]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))
