"""Ground-truth overlap of two views and the overlap IoU of predicted confidences (paper Tab. "Overlapping IoU").

Definition (the one :mod:`cogpose.data.pairs` documents for the pairs' ``overlap`` ratio): after GT alignment,
a point of one view *overlaps* when its nearest neighbour in the other view lies within

    ``threshold = max(OVERLAP_FACTOR * diameter, OVERLAP_MIN_MM) = max(0.05 x diameter, 5 mm)``.

The predicted overlap of a method with per-point confidences is ``confidence > 0.5`` (paper Sec. 4, "Overlapping
Prediction"). The IoU of a pair is computed over the points of *both* views together:
``|pred & gt| / |pred | gt|`` (1 when both sets are empty, i.e. nothing overlaps and nothing is predicted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cogpose.data.pairs import OVERLAP_FACTOR, OVERLAP_MIN_MM
from cogpose.errors import InputError

__all__ = ["overlap_threshold_mm", "gt_overlap_masks", "match_inlier_share", "roc_auc", "overlap_iou", "OverlapIoU", "nn_distances", "CONF_THRESHOLD"]

#: confidences above this value are predicted as overlapping (paper: 0.5).
CONF_THRESHOLD = 0.5


def overlap_threshold_mm(diameter: float) -> float:
    """``max(OVERLAP_FACTOR * diameter, OVERLAP_MIN_MM)`` in mm."""
    return max(OVERLAP_FACTOR * float(diameter), OVERLAP_MIN_MM)


def _cloud(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name}: expected points [N, 3], got shape {a.shape}")
    return a


def nn_distances(points_a: np.ndarray, points_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour of every point of ``points_a [N, 3]`` in ``points_b [M, 3]`` (same frame).

    Returns ``(dist float64 [N], idx int64 [N])``; ``dist`` is ``inf`` (``idx`` = -1) when ``points_b`` is empty.
    """
    from scipy.spatial import cKDTree

    a, b = _cloud(points_a, "points_a"), _cloud(points_b, "points_b")
    if len(b) == 0 or len(a) == 0:
        return np.full(len(a), np.inf), np.full(len(a), -1, dtype=np.int64)
    d, i = cKDTree(b).query(a, k=1)
    return np.asarray(d, dtype=np.float64), np.asarray(i, dtype=np.int64)


def gt_overlap_masks(
    points_q: np.ndarray, points_r: np.ndarray, T_q_r: np.ndarray, threshold_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """GT overlap of a query cloud ``[N, 3]`` (query camera, mm) and a reference cloud ``[M, 3]`` (reference
    camera, mm) given the GT ``T_q_r [4, 4]`` (reference camera -> query camera).

    Returns ``(overlap_q bool [N], overlap_r bool [M])``.
    """
    pq, pr = _cloud(points_q, "points_query"), _cloud(points_r, "points_reference")
    T = np.asarray(T_q_r, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("T_q_r: expected a finite 4x4 matrix")
    pr_in_q = pr @ T[:3, :3].T + T[:3, 3]
    dq, _ = nn_distances(pq, pr_in_q)
    dr, _ = nn_distances(pr_in_q, pq)  # distances are frame-independent: measure both in the query frame
    return dq <= threshold_mm, dr <= threshold_mm


def match_inlier_share(
    points_q: np.ndarray, points_r: np.ndarray, matches: np.ndarray, T_q_r: np.ndarray, threshold_mm: float
) -> tuple[float, int]:
    """How many of a matcher's matches are right, among the query points that have a partner.

    The yardstick counterpart of the trainer's ``inlier_ratio`` (:func:`cogpose.train.validate.match_inlier_ratio`):
    a query point has a partner when, moved by the GT into the reference camera, it lies within ``threshold_mm``
    of some reference point; its match is right when the matched reference point lies within ``threshold_mm``
    of it too.

    Args:
        points_q: ``[N, 3]`` query points (query camera, mm). points_r: ``[M, 3]`` reference points (mm).
        matches: int ``[K, 2]`` (query index, reference index); at most one match per query point is expected
            (an argmax of a plan or a feature nearest neighbour); query points without a match count as wrong.
        T_q_r: float ``[4, 4]`` GT reference camera -> query camera. threshold_mm: partner distance.

    Returns:
        ``(share, n_partner)``: the share of the query points with a partner whose match is right (0.0 when no
        point has a partner) and the number of query points with a partner.
    """
    pq, pr = _cloud(points_q, "points_query"), _cloud(points_r, "points_reference")
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    if len(m) and (m[:, 0].min() < 0 or m[:, 0].max() >= len(pq) or m[:, 1].min() < 0 or m[:, 1].max() >= len(pr)):
        raise InputError(f"matches: indices out of range for {len(pq)} query / {len(pr)} reference points")
    T = np.asarray(T_q_r, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError("T_q_r: expected a finite 4x4 matrix")
    Ti = np.linalg.inv(T)
    pq_in_r = pq @ Ti[:3, :3].T + Ti[:3, 3]
    d, _ = nn_distances(pq_in_r, pr)
    has = d <= threshold_mm
    n = int(has.sum())
    if n == 0:
        return 0.0, 0
    right = np.zeros(len(pq), dtype=bool)
    if len(m):
        ok = np.linalg.norm(pr[m[:, 1]] - pq_in_r[m[:, 0]], axis=1) <= threshold_mm
        right[m[ok, 0]] = True
    return float((right & has).sum() / n), n


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """ROC AUC of ``scores [N]`` for boolean ``labels [N]``: the probability that a random positive scores above a
    random negative (ties count one half; Mann-Whitney U over average ranks). None when a class is empty.

    Used to ask whether the confidences mark the GT overlap (``benchmarks/diag_confidence_overlap.py``).
    """
    from scipy.stats import rankdata

    s, y = np.asarray(scores, dtype=np.float64).ravel(), np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise InputError(f"scores / labels: expected the same length, got {s.shape[0]} and {y.shape[0]}")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = rankdata(s)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@dataclass
class OverlapIoU:
    """Overlap IoU of one pair and its parts (point counts over both views)."""

    iou: float
    n_pred: int
    n_gt: int
    n_inter: int
    gt_fraction_query: float
    gt_fraction_reference: float


def overlap_iou(
    conf_q: np.ndarray,
    conf_r: np.ndarray,
    points_q: np.ndarray,
    points_r: np.ndarray,
    T_q_r: np.ndarray,
    threshold_mm: float,
    conf_threshold: float = CONF_THRESHOLD,
) -> OverlapIoU:
    """IoU of predicted (``conf > conf_threshold``) vs GT overlapping points over both views.

    Args:
        conf_q: float [N] confidences of ``points_q [N, 3]`` (query camera, mm).
        conf_r: float [M] confidences of ``points_r [M, 3]`` (reference camera, mm).
        T_q_r: float [4, 4] GT reference camera -> query camera.
        threshold_mm: overlap distance (:func:`overlap_threshold_mm`).
    """
    cq = np.asarray(conf_q, dtype=np.float64).reshape(-1)
    cr = np.asarray(conf_r, dtype=np.float64).reshape(-1)
    pq, pr = _cloud(points_q, "points_query"), _cloud(points_r, "points_reference")
    if len(cq) != len(pq):
        raise InputError(f"conf_query: {len(cq)} confidences for {len(pq)} query points")
    if len(cr) != len(pr):
        raise InputError(f"conf_reference: {len(cr)} confidences for {len(pr)} reference points")
    gq, gr = gt_overlap_masks(pq, pr, T_q_r, threshold_mm)
    pred = np.concatenate([cq > conf_threshold, cr > conf_threshold])
    gt = np.concatenate([gq, gr])
    inter = int(np.count_nonzero(pred & gt))
    union = int(np.count_nonzero(pred | gt))
    return OverlapIoU(
        iou=float(inter / union) if union else 1.0,
        n_pred=int(pred.sum()),
        n_gt=int(gt.sum()),
        n_inter=inter,
        gt_fraction_query=float(gq.mean()) if len(gq) else 0.0,
        gt_fraction_reference=float(gr.mean()) if len(gr) else 0.0,
    )
