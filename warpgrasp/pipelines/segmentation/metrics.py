"""How well predicted object masks match ground truth: the protocol of unseen-object instance
segmentation papers (UOIS-Net and after, on OSD and OCID). Predicted objects are matched to
true ones by the Hungarian algorithm on their pixel F-measure; overlap precision is matched
true-positive pixels over predicted object pixels, recall the same over true object pixels;
boundary P/R/F does the same on mask outlines with a pixel tolerance; %75 is the share of true
objects whose matched F-measure exceeds 0.75."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class SegmentationScore:
    precision: float
    recall: float
    f_measure: float
    boundary_precision: float
    boundary_recall: float
    boundary_f_measure: float
    objects_over_75: float  # share of true objects matched with F > 0.75


def _f(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


def _ids(labels: np.ndarray) -> np.ndarray:
    ids = np.unique(labels)
    return ids[ids > 0]


def _outline(mask: np.ndarray) -> np.ndarray:
    return mask & ~ndimage.binary_erosion(mask, border_value=0)


def _match(pred: np.ndarray, truth: np.ndarray) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Hungarian matching on pixel F-measure: (pred id, true id) pairs and the F table."""
    p_ids, t_ids = _ids(pred), _ids(truth)
    if len(p_ids) == 0 or len(t_ids) == 0:
        return [], np.zeros((len(p_ids), len(t_ids)))
    # joint histogram of (pred, truth) labels: the intersections of every pair at once
    p_index = np.searchsorted(p_ids, pred.ravel())
    t_index = np.searchsorted(t_ids, truth.ravel())
    both = (pred.ravel() > 0) & (truth.ravel() > 0)
    both &= p_ids[np.minimum(p_index, len(p_ids) - 1)] == pred.ravel()
    inter = np.zeros((len(p_ids), len(t_ids)))
    np.add.at(inter, (p_index[both], t_index[both]), 1)
    p_area = np.array([(pred == i).sum() for i in p_ids], dtype=float)
    t_area = np.array([(truth == i).sum() for i in t_ids], dtype=float)
    f = 2 * inter / (p_area[:, None] + t_area[None, :])
    rows, cols = linear_sum_assignment(-f)
    return [(int(p_ids[r]), int(t_ids[c])) for r, c in zip(rows, cols, strict=True)], f


def score_segmentation(
    pred: np.ndarray, truth: np.ndarray, boundary_px: int = 3
) -> SegmentationScore:
    """Score one frame. ``pred`` and ``truth`` are (H, W) int label images, 0 = no object."""
    if pred.shape != truth.shape:
        raise ValueError(f"prediction is {pred.shape}, ground truth is {truth.shape}")
    pairs, f = _match(pred, truth)
    n_true = len(_ids(truth))
    if n_true == 0 and len(_ids(pred)) == 0:
        return SegmentationScore(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    tp = sum(int(np.count_nonzero((pred == p) & (truth == t))) for p, t in pairs)
    precision = tp / max(1, int(np.count_nonzero(pred > 0)))
    recall = tp / max(1, int(np.count_nonzero(truth > 0)))
    # boundaries: a predicted outline pixel counts when a matched true outline is within tolerance
    b_tp_p = b_tp_r = 0
    b_pred = sum(int(np.count_nonzero(_outline(pred == i))) for i in _ids(pred))
    b_true = sum(int(np.count_nonzero(_outline(truth == i))) for i in _ids(truth))
    disk = ndimage.generate_binary_structure(2, 1)
    for p, t in pairs:
        op, ot = _outline(pred == p), _outline(truth == t)
        near_t = ndimage.binary_dilation(ot, disk, iterations=boundary_px)
        near_p = ndimage.binary_dilation(op, disk, iterations=boundary_px)
        b_tp_p += int(np.count_nonzero(op & near_t))
        b_tp_r += int(np.count_nonzero(ot & near_p))
    bp, br = b_tp_p / max(1, b_pred), b_tp_r / max(1, b_true)
    p_ids, t_ids = list(_ids(pred)), list(_ids(truth))
    good = sum(f[p_ids.index(p), t_ids.index(t)] > 0.75 for p, t in pairs)
    return SegmentationScore(
        float(precision),
        float(recall),
        _f(float(precision), float(recall)),
        float(bp),
        float(br),
        _f(float(bp), float(br)),
        float(good / max(1, n_true)),
    )


def label_image(masks: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Masks -> one (H, W) int32 label image (1..n), smaller masks drawn over larger ones."""
    out = np.zeros(shape, dtype=np.int32)
    for k in sorted(range(len(masks)), key=lambda k: -int(masks[k].sum())):
        out[masks[k]] = k + 1
    return out


@dataclass(frozen=True)
class PointScore:
    """Masks scored against one annotated pixel per object (``../shared/data/annotations.json``):
    an object is alone when the smallest mask holding its pixel holds no other annotated one."""

    objects: int
    alone: int
    merged: int
    missed: int
    spurious: int  # masks holding no annotated pixel
    alone_ids: tuple[int, ...]  # which annotated objects are alone, and in which mask
    owner: tuple[int, ...]  # per annotated object, the index of its mask or -1


def score_points(
    masks: list[np.ndarray], points_xy: list[tuple[int, int]], tolerance_px: int = 4
) -> PointScore:
    """``tolerance_px``: a pixel on a mask's very edge (masks lose a few pixels there, where
    depth is missing) counts as inside when the mask, dilated this much, holds it."""
    # (iterations=0 would dilate until nothing changes)
    grown = [
        ndimage.binary_dilation(m, iterations=tolerance_px) if tolerance_px else m for m in masks
    ]
    owner = []
    for x, y in points_xy:
        hits = [i for i, m in enumerate(grown) if m[y, x]]
        owner.append(min(hits, key=lambda i: int(masks[i].sum())) if hits else -1)
    counts = np.bincount([o for o in owner if o >= 0], minlength=len(masks))
    alone = tuple(j for j, o in enumerate(owner) if o >= 0 and counts[o] == 1)
    merged = sum(1 for o in owner if o >= 0 and counts[o] > 1)
    return PointScore(
        objects=len(points_xy),
        alone=len(alone),
        merged=merged,
        missed=sum(1 for o in owner if o < 0),
        spurious=int((counts == 0).sum()),
        alone_ids=alone,
        owner=tuple(owner),
    )
