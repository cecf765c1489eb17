"""Joining proposals that are parts of one object. The boundary cues over-cut where one object
bends or hides itself: a cup's or bowl's inside, seen over its front rim, is cut from its
outside; a mug's handle from its body; a real camera's smoothed depth turns a rim into a
slope whose foot reads as a crease. Such a part does not stand on the table by itself, and it
is the colour of the part it joins, which two objects, one resting on the other, rarely are.
Pieces too small to be objects join their neighbour whatever their colour."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class MergeConfig:
    min_object_px: int = 150  # a region smaller than this is a piece of its neighbour (640x480)
    max_colour_distance: float = 0.05  # chromaticity (r, g of r+g+b) distance of one object
    # a part that stands on the table too (a mug's inside reaches down to its floor) joins
    # only at a colour this close
    same_colour_distance: float = 0.035
    min_border_fraction: float = 0.1  # of the part's outline shared with what it joins
    base_height_m: float = 0.02  # a region with pixels this low over the table stands there
    min_base_px: int = 10


def adjacency(labels: np.ndarray) -> dict[tuple[int, int], int]:
    """Shared border length in pixel pairs (4-neighbours) of each pair of touching regions
    (a < b)."""
    flat_pairs = []
    for a, b in ((labels[:, :-1], labels[:, 1:]), (labels[:-1, :], labels[1:, :])):
        a, b = a.ravel(), b.ravel()
        touch = (a > 0) & (b > 0) & (a != b)
        lo, hi = np.minimum(a[touch], b[touch]), np.maximum(a[touch], b[touch])
        flat_pairs.append(lo.astype(np.int64) * (int(labels.max()) + 1) + hi)
    keys = np.concatenate(flat_pairs)
    if len(keys) == 0:
        return {}
    uniq, counts = np.unique(keys, return_counts=True)
    n = int(labels.max()) + 1
    return {(int(k // n), int(k % n)): int(c) for k, c in zip(uniq, counts, strict=True)}


def chromaticity(color: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median (r, g) chromaticity (2,) of the masked pixels: colour without brightness, so a
    shaded inside matches its lit outside."""
    c = color[mask].astype(np.float64)
    s = np.maximum(c.sum(1, keepdims=True), 1.0)
    return np.median(c[:, :2] / s, axis=0)


def outline_length(mask: np.ndarray) -> int:
    """Pixel pairs (4-neighbours) across the mask's outline."""
    m = np.pad(mask, 1)
    return int((m[:, 1:] != m[:, :-1]).sum() + (m[1:, :] != m[:-1, :]).sum())


def merge_parts(
    labels: np.ndarray,
    color: np.ndarray,
    height: np.ndarray,
    over_table: np.ndarray,
    config: MergeConfig = MergeConfig(),
    min_object_px: int | None = None,
) -> np.ndarray:
    """Labels (H, W) with parts joined to their object, renumbered 1..n (largest first).
    ``height`` (H, W) above the table (NaN unknown), ``over_table`` (H, W) bool."""
    labels = labels.copy()
    small = config.min_object_px if min_object_px is None else min_object_px
    with np.errstate(invalid="ignore"):
        low = (height < config.base_height_m) & over_table
    # rounds: every region joins at most one other per round, best candidates first, so a
    # frame with hundreds of pieces takes a few rounds, not one pass per merge
    while True:
        adj = adjacency(labels)
        if not adj:
            break
        areas = np.bincount(labels.ravel())
        stands = np.bincount(labels.ravel(), weights=low.ravel(), minlength=len(areas))
        boxes = ndimage.find_objects(labels)
        involved = {k for pair in adj for k in pair}
        chroma = {k: chromaticity(color[boxes[k - 1]], labels[boxes[k - 1]] == k) for k in involved}
        outline = {k: outline_length(labels[boxes[k - 1]] == k) for k in involved}
        candidates: list[tuple[float, int, int]] = []  # (priority, part, whole)
        for (a, b), border in adj.items():
            part, whole = (a, b) if areas[a] <= areas[b] else (b, a)
            if areas[part] < small:
                prio = 2.0 + border / 1e6  # a piece: to its longest-bordering neighbour
            elif border >= config.min_border_fraction * outline[part] and (
                np.linalg.norm(chroma[part] - chroma[whole])
                <= (
                    config.max_colour_distance
                    if stands[part] < config.min_base_px
                    else config.same_colour_distance
                )
            ):
                prio = 1.0 + border / 1e6
            else:
                continue
            candidates.append((prio, part, whole))
        if not candidates:
            break
        relabel = np.arange(len(areas))
        touched: set[int] = set()
        for _, part, whole in sorted(candidates, reverse=True):
            if part in touched or whole in touched:
                continue
            relabel[part] = whole
            touched.update((part, whole))
        labels = relabel[labels]
    return renumber(labels)


def renumber(labels: np.ndarray) -> np.ndarray:
    """Labels 1..n by size, largest first; 0 stays 0."""
    ids, inverse = np.unique(labels, return_inverse=True)
    sizes = np.bincount(inverse.ravel())
    keep = ids > 0
    order = np.argsort(-np.where(keep, sizes, -1), kind="stable")[: int(keep.sum())]
    relabel = np.zeros(len(ids), dtype=np.int32)
    relabel[order] = np.arange(1, len(order) + 1)
    return relabel[inverse].reshape(labels.shape)
