"""Score proposals against the reference view: colour statistics, metric size / shape, backbone descriptors.

The reference view (its mask, depth and intrinsics) gives what a proposal must match:

* **size and shape** (:class:`ShapeStats`): the 3D points of the mask, their principal axes and the robust
  extent along each (5th-95th percentile, mm), sorted. A proposal's extents are compared axis by axis in log
  ratio: ``exp(-sum_i w_i log(e_q,i / e_r,i)^2 / (2 sigma^2))`` over the two largest axes (the third, the
  visible thickness, depends most on the viewpoint). This tells a look-alike of another size apart.
* **colour** (:class:`ColourStats`): a joint CIE Lab histogram (L* 4 x a* 8 x b* 8 bins, a*, b* clipped to
  +-60), compared by the Bhattacharyya coefficient.
* **appearance** (:func:`descriptor_similarity`): the backbone's per-pixel descriptors (``xfeat_mnv2`` by
  default) at pixels of the proposal against those of the reference: the mean over proposal pixels of the best
  cosine similarity to a reference pixel, mapped from the backbone's chance level to 1.

The cues are combined geometrically (:func:`combine`), so a proposal must agree on all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ShapeStats", "ColourStats", "shape_stats", "colour_stats", "lab_bin", "colour_probability",
           "size_similarity", "colour_similarity", "combine"]

#: L*, a*, b* bins of the colour histogram and the a*, b* range covered (beyond it: the edge bins).
LAB_BINS = (4, 8, 8)
AB_RANGE = 60.0


@dataclass(frozen=True)
class ShapeStats:
    """Metric extent of a point set: ``extents [3]`` (mm, sorted decreasing) along its principal axes, the
    ``centre [3]`` (mm, camera frame) and ``n`` points."""

    extents: np.ndarray
    centre: np.ndarray
    n: int


@dataclass(frozen=True)
class ColourStats:
    """Normalised joint Lab histogram ``hist [L * A * B]`` of a region."""

    hist: np.ndarray


def shape_stats(points: np.ndarray, max_points: int = 1000) -> ShapeStats:
    """:class:`ShapeStats` of camera-frame points ``[N, 3]`` (mm): PCA axes, 5-95th percentile extents (of at
    most ``max_points``, every n-th point)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) > max_points:
        p = p[:: int(np.ceil(len(p) / max_points))]
    if len(p) < 4:
        return ShapeStats(np.zeros(3), p.mean(0) if len(p) else np.zeros(3), len(p))
    centre = np.median(p, 0)
    q = p - centre
    _, _, vt = np.linalg.svd(q - q.mean(0), full_matrices=False)
    proj = q @ vt.T
    lo, hi = np.percentile(proj, [5.0, 95.0], axis=0)
    ext = np.sort(hi - lo)[::-1]
    return ShapeStats(ext, centre, len(points))


def lab_bin(lab: np.ndarray, bins: tuple[int, int, int] = LAB_BINS) -> np.ndarray:
    """Histogram bin ``int [...]`` of Lab colours ``[..., 3]``."""
    x = np.asarray(lab, np.float32)
    nl, na, nb = bins
    li = np.clip((x[..., 0] / 100.0 * nl).astype(np.int64), 0, nl - 1)
    ai = np.clip(((x[..., 1] + AB_RANGE) / (2 * AB_RANGE) * na).astype(np.int64), 0, na - 1)
    bi = np.clip(((x[..., 2] + AB_RANGE) / (2 * AB_RANGE) * nb).astype(np.int64), 0, nb - 1)
    return (li * na + ai) * nb + bi


def colour_stats(lab: np.ndarray, bins: tuple[int, int, int] = LAB_BINS) -> ColourStats:
    """:class:`ColourStats` of Lab pixels ``[N, 3]``."""
    x = np.asarray(lab, np.float32).reshape(-1, 3)
    nl, na, nb = bins
    h = np.bincount(lab_bin(x, bins), minlength=nl * na * nb).astype(np.float64)
    return ColourStats(h / max(h.sum(), 1.0))


def colour_probability(lab: np.ndarray, object_hist: ColourStats, region_hist: ColourStats,
                       bins: tuple[int, int, int] = LAB_BINS) -> np.ndarray:
    """Histogram back-projection: ``h_obj(c) / (h_obj(c) + h_region(c))`` for Lab pixels ``[..., 3]`` -> ``[...]``
    in ``[0, 1]``; above 0.5 where a colour is more typical of the object than of the region around it."""
    b = lab_bin(lab, bins)
    ho, hr = object_hist.hist[b], region_hist.hist[b]
    return ho / np.maximum(ho + hr, 1e-12)


def size_similarity(query: ShapeStats, reference: ShapeStats, sigma: float = 0.25,
                    weights: tuple[float, float, float] = (1.0, 1.0, 0.0)) -> float:
    """``exp(-sum_i w_i log(e_q,i / e_r,i)^2 / (2 sigma^2) / sum w)`` in ``(0, 1]`` (0 for a degenerate set)."""
    eq, er = np.asarray(query.extents), np.asarray(reference.extents)
    w = np.asarray(weights, np.float64)
    use = w > 0
    if np.any(eq[use] <= 0) or np.any(er[use] <= 0):
        return 0.0
    d2 = float((w[use] * np.log(eq[use] / er[use]) ** 2).sum() / w[use].sum())
    return float(np.exp(-0.5 * d2 / sigma**2))


def colour_similarity(query: ColourStats, reference: ColourStats) -> float:
    """Bhattacharyya coefficient of two histograms, in ``[0, 1]``."""
    return float(np.sqrt(query.hist * reference.hist).sum())


def combine(scores: dict[str, float], weights: dict[str, float]) -> float:
    """Weighted geometric mean ``prod_k s_k^(w_k / sum w)`` of the cues present in both dicts, in ``[0, 1]``."""
    keys = [k for k in weights if k in scores and weights[k] > 0]
    if not keys:
        return 0.0
    total = sum(weights[k] for k in keys)
    logs = [weights[k] * np.log(max(float(scores[k]), 1e-6)) for k in keys]
    return float(np.exp(sum(logs) / total))
