"""The wide-baseline yardstick: pairs binned by GT relative rotation over the whole 0-180 deg range.

A pose method is only useful for single-reference estimation if it survives the viewpoint changes a reference
from another video brings (typically 60-180 deg). This module holds the pieces of that benchmark
(``benchmarks/bench_wide.py`` is the command):

* :func:`load_shard_views` reads the target views of held-out ``cogpose synth`` shards (one view per image);
* :func:`select_binned_pairs` draws a fixed number of pairs per GT-rotation bin, balanced over objects and
  deterministic for a seed;
* :func:`detect_symmetries` finds the geometric symmetries of a mesh (BOP ``models_info`` style), so that
  :func:`symmetric_rotation_error` can score symmetric objects the way BOP does; objects symmetric about more than
  one axis (balls) have no defined rotation and are left out (:func:`is_degenerate`);
* :func:`synth_symmetries` gives those symmetries for every object of a ``cogpose synth`` folder, and
  :func:`cross_scene_pairs` the real pairs of a BOP dataset whose reference is in another scene;
* :func:`bin_summary` and :func:`plot_error_vs_rotation` give the per-bin table and the picture;
* :func:`view_overlap` measures the GT shared surface of a pair (symmetry-aware) and :func:`overlap_summary` gives
  the table by shared surface: how often the right pose is the top one / among the top 3, and how often the
  estimator flags the pair as ambiguous (:mod:`cogpose.inference.ambiguity`);
* :func:`pool_records` and :func:`paired_comparison` compare two methods pair by pair (over one draw or several
  pooled), with an exact sign test on the pairs only one of them solves: whether "A beats B in a bin" is more
  than the luck of 40 pairs.

Rotation error of a relative pose ``T_q_r``: the query's object pose is ``T_q_r @ T_r_model``; its error against
``T_q_model`` is ``min_S angle(R_est, R_gt R_S)`` over the object's symmetry rotations ``S`` (identity only for an
asymmetric object).
"""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from cogpose.data.view_cache import ROTATION_BINS
from cogpose.errors import InputError
from cogpose.geometry.transforms import rotation_angle_deg

__all__ = [
    "WIDE_BINS",
    "load_shard_views",
    "pair_rotation_deg",
    "select_binned_pairs",
    "detect_symmetries",
    "is_degenerate",
    "symmetric_rotation_error",
    "synth_symmetries",
    "cross_scene_pairs",
    "bin_summary",
    "OVERLAP_BINS",
    "view_overlap",
    "overlap_label",
    "overlap_summary",
    "pool_records",
    "sign_test_p",
    "paired_comparison",
    "plot_error_vs_rotation",
    "score_calibration",
    "plot_score_calibration",
]

#: GT relative rotation bins of the yardstick (degrees, [lo, hi)): the training sampler's bins
WIDE_BINS = ROTATION_BINS


def bin_label(b: tuple[float, float]) -> str:
    return f"{int(b[0])}-{int(round(b[1]))}"


# --------------------------------------------------------------------------------------------- views
def load_shard_views(
    shards: str | Path | Sequence[str | Path],
    targets_only: bool = True,
    min_visib_fract: float = 0.3,
    min_points: int = 200,
) -> list:
    """The annotated views of BOP-webdataset shards as :class:`~cogpose.data.views.RGBDView` (with GT pose).

    ``targets_only``: only instance 0 of each image (``cogpose synth`` writes the target first); otherwise
    every instance with ``visib_fract >= min_visib_fract``. Views with fewer than ``min_points`` valid depth
    pixels in their mask are skipped. Views of one image share its arrays (no copies).
    """
    from cogpose.data.shards import candidate_instances, decode_sample, decoded_view, expand_shards, iter_shard_samples, parse_meta

    views = []
    for sample in iter_shard_samples(expand_shards(shards)):
        try:
            meta = parse_meta(sample)
        except InputError:
            continue
        keep = [i for i in candidate_instances(meta, min_visib_fract, 0) if i == 0 or not targets_only]
        if not keep:
            continue
        d = decode_sample(sample, meta)
        views += [v for v in (decoded_view(d, i, min_points) for i in keep) if v is not None]
    if not views:
        raise InputError(f"shards {shards}: no annotated views found")
    return views


def pair_rotation_deg(T_q_model: np.ndarray, T_r_model: np.ndarray) -> float:
    """Angle (deg) of the GT relative rotation ``R_q R_r^T`` between two views of an object (the pair reader's
    measure, :func:`cogpose.data.shards._rotation_angle_deg`)."""
    from cogpose.data.shards import _rotation_angle_deg

    return _rotation_angle_deg(np.asarray(T_q_model)[:3, :3], np.asarray(T_r_model)[:3, :3])


def select_binned_pairs(
    views: Sequence[Any],
    per_bin: int = 40,
    bins: Sequence[tuple[float, float]] = WIDE_BINS,
    seed: int = 0,
    exclude_objects: Iterable[int] = (),
) -> list[dict]:
    """Up to ``per_bin`` pairs of views of the same object in every GT-rotation bin.

    Every unordered pair of views of one object is a candidate; within a bin the candidates are drawn round-robin
    over objects (each object's list shuffled by ``seed``), so the objects are as balanced as the data allow.
    Query / reference order is random. Returns ``[{"query": i, "reference": j, "rotation_deg", "bin"}]``
    (indices into ``views``), sorted by bin then draw order. Deterministic for a given ``views`` and ``seed``.
    """
    rng = np.random.default_rng(int(seed))
    skip = {int(o) for o in exclude_objects}
    by_obj: dict[int, list[int]] = collections.defaultdict(list)
    for i, v in enumerate(views):
        if int(v.obj_id) not in skip:
            by_obj[int(v.obj_id)].append(i)
    cands: dict[int, dict[int, list[tuple[int, int, float]]]] = {b: collections.defaultdict(list) for b in range(len(bins))}
    for obj in sorted(by_obj):
        idx = by_obj[obj]
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                i, j = idx[a], idx[b]
                ang = pair_rotation_deg(views[i].pose, views[j].pose)
                for k, (lo, hi) in enumerate(bins):
                    if lo <= ang < hi:
                        cands[k][obj].append((i, j, ang))
                        break
    out = []
    for k in range(len(bins)):
        lists = {o: [c[int(n)] for n in rng.permutation(len(c))] for o, c in sorted(cands[k].items())}
        taken = 0
        while taken < per_bin and any(lists.values()):
            for o in list(lists):
                if not lists[o] or taken >= per_bin:
                    continue
                i, j, ang = lists[o].pop()
                if rng.random() < 0.5:
                    i, j = j, i
                out.append({"query": i, "reference": j, "rotation_deg": ang, "bin": bin_label(bins[k])})
                taken += 1
    return out


# --------------------------------------------------------------------------------------------- symmetries
def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def detect_symmetries(
    vertices: np.ndarray,
    faces: np.ndarray,
    tol: float = 0.01,
    n_points: int = 4000,
    seed: int = 0,
) -> dict:
    """Geometric symmetries of a mesh as a BOP ``models_info`` entry (``symmetries_discrete`` /
    ``symmetries_continuous``, mm).

    Candidates are rotations about the three principal axes through the surface centroid (as BOP's annotated
    symmetries of YCB-V / T-LESS objects are): continuous when every rotation by 30, 60, ..., 330 deg maps the
    surface onto itself, else the n-fold turns (n = 2, 3, 4, 6) that do. A rotation ``S`` counts as a symmetry
    when the mean distance of the rotated surface samples to the original surface (dense samples, nearest
    neighbour) is below ``tol`` x diameter and their 95th percentile below ``3 tol`` x diameter. Geometry only:
    a textured can counts as symmetric, as in BOP.

    Args:
        vertices: ``[V, 3]`` (mm). faces: ``[F, 3]`` int.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"mesh: expected vertices [V, 3] and faces [F, 3], got {v.shape} and {f.shape}")
    rng = np.random.default_rng(seed)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise InputError("mesh: zero surface area")

    def sample(n: int) -> np.ndarray:
        fi = rng.choice(len(f), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        t = tri[fi]
        return (1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]

    dense = sample(n_points * 8)
    pts = sample(n_points)
    centre = (dense * 1.0).mean(0)
    diam = float(np.linalg.norm(v.max(0) - v.min(0)))
    tree = cKDTree(dense)
    evals, evecs = np.linalg.eigh(np.cov((dense - centre).T))

    def is_sym(R: np.ndarray) -> bool:
        q = (pts - centre) @ R.T + centre
        d, _ = tree.query(q)
        return bool(d.mean() < tol * diam and np.percentile(d, 95) < 3 * tol * diam)

    discrete: list[np.ndarray] = []
    continuous: list[dict] = []
    for k in range(3):
        axis = evecs[:, k]
        if all(is_sym(_axis_rotation(axis, math.radians(a))) for a in range(30, 360, 30)):
            continuous.append({"axis": axis.tolist(), "offset": centre.tolist()})
            continue
        for n in (6, 4, 3, 2):
            if is_sym(_axis_rotation(axis, 2 * math.pi / n)):
                for m in range(1, n):
                    R = _axis_rotation(axis, 2 * math.pi * m / n)
                    T = np.eye(4)
                    T[:3, :3] = R
                    T[:3, 3] = centre - R @ centre
                    discrete.append(T)
                break
    if continuous:
        # a continuous symmetry about one axis absorbs the turns about it; flips about the other axes stay
        ax = np.asarray(continuous[0]["axis"])
        discrete = [T for T in discrete if abs(abs(_rot_axis(T[:3, :3]) @ ax) - 1.0) > 1e-3]
    return {
        "diameter": diam,
        "symmetries_discrete": [T.reshape(-1).tolist() for T in discrete],
        "symmetries_continuous": continuous,
    }


def _rot_axis(R: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eig(R)
    a = np.real(V[:, np.argmin(np.abs(w - 1.0))])
    return a / np.linalg.norm(a)


def is_degenerate(model_info: Mapping[str, Any]) -> bool:
    """True when the symmetries leave the rotation undefined (continuous about two or more axes: a ball)."""
    return len(model_info.get("symmetries_continuous") or []) >= 2


def symmetric_rotation_error(R_est: np.ndarray, R_gt: np.ndarray, sym_R: np.ndarray | None = None) -> float:
    """``min_S angle(R_est, R_gt R_S)`` in degrees; ``sym_R [S, 3, 3]`` model -> model (None: identity only)."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    Rs = np.eye(3)[None] if sym_R is None else np.asarray(sym_R, dtype=np.float64)
    cand = R_gt[None] @ Rs  # [S, 3, 3]
    return float(rotation_angle_deg(R_est.T[None] @ cand).min())


# --------------------------------------------------------------------------------------------- tables
def synth_symmetries(shards: Sequence[str | Path]) -> tuple[dict[int, np.ndarray], dict[int, str], list[int]]:
    """The objects of a ``cogpose synth`` folder (``shards[0]``, rebuilt from its ``synth_config.json``) ->
    symmetry rotations ``[S, 3, 3]`` per obj_id (:func:`detect_symmetries`, BOP-discretised), names per obj_id,
    and the obj_ids whose rotation is undefined (:func:`is_degenerate`)."""
    from cogpose.data.bop_io import symmetry_arrays
    from cogpose.synth.writer import ObjectLibrary, SynthConfig

    params = json.loads((Path(shards[0]) / "synth_config.json").read_text())
    params.pop("format_version", None)
    lib = ObjectLibrary(SynthConfig(**params))
    syms, names, degenerate = {}, {}, []
    for i in range(len(lib)):
        obj = lib.get(i)
        info = detect_symmetries(obj.vertices, obj.faces)
        names[int(obj.obj_id)] = obj.name
        if is_degenerate(info):
            degenerate.append(int(obj.obj_id))
        syms[int(obj.obj_id)] = symmetry_arrays(info, max_sym_disc_step=0.01)[0]
    return syms, names, degenerate


def cross_scene_pairs(root: str | Path) -> list[dict]:
    """The default single-reference protocol's pairs of the BOP dataset at ``root``
    (:func:`cogpose.data.pairs.make_pairs`) whose reference lies in another scene: per pair the ``query`` /
    ``reference`` views, GT ``rotation_deg``, ``overlap``, ``obj_id``, BOP symmetries ``sym_R [S, 3, 3]``, a
    ``label`` and the yardstick ``bin``."""
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import make_pairs

    ds = BopDataset(root)
    out = []
    for p in make_pairs(ds, compute_overlap=True):
        if p.same_scene:
            continue
        q, r = p.query, p.reference
        out.append({
            "query": ds.view(q.scene_id, q.im_id, q.gt_id), "reference": ds.view(r.scene_id, r.im_id, r.gt_id),
            "rotation_deg": float(p.rotation_deg), "overlap": p.overlap, "obj_id": int(q.obj_id),
            "sym_R": np.stack([s["R"] for s in ds.symmetries(int(q.obj_id))]),
            "label": f"{q.scene_id}/{q.im_id}/{q.gt_id} <- {r.scene_id}/{r.im_id}/{r.gt_id}",
            "bin": bin_label(next(b for b in WIDE_BINS if b[0] <= p.rotation_deg < b[1])),
        })  # fmt: skip
    return out


def bin_summary(records: Sequence[Mapping[str, Any]], bins: Sequence[tuple[float, float]] = WIDE_BINS) -> list[dict]:
    """Per-bin rows from per-pair records ``{"bin", "rot_err_deg", "pos_err_mm", "time_s"}`` (+ an ``all`` row).

    Row: ``bin, pairs, median_rot_deg, under_10, under_30`` (fractions), ``median_pos_mm``, ``time_s`` (mean).
    """
    rows = []
    labels = [bin_label(b) for b in bins] + ["all"]
    for lab in labels:
        rs = [r for r in records if lab == "all" or r["bin"] == lab]
        if not rs:
            continue
        e = np.array([r["rot_err_deg"] for r in rs], dtype=np.float64)
        p = np.array([r["pos_err_mm"] for r in rs], dtype=np.float64)
        rows.append({
            "bin": lab, "pairs": len(rs), "median_rot_deg": float(np.median(e)),
            "under_10": float((e < 10).mean()), "under_30": float((e < 30).mean()),
            "median_pos_mm": float(np.median(p)), "time_s": float(np.mean([r["time_s"] for r in rs])),
        })  # fmt: skip
    return rows


#: GT shared-surface bins of the yardstick's second table ([lo, hi), the last includes 1)
OVERLAP_BINS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, 1.01))


def view_overlap(query: Any, reference: Any, sym_R: np.ndarray | None = None, max_points: int = 2048,
                 seed: int = 0) -> float:
    """GT shared surface of two views with GT poses (``pose`` = ``T_cam_model``): the mean of the two views'
    overlap shares (:func:`cogpose.eval.overlap.gt_overlap_masks`: a point overlaps when the other view, GT-aligned,
    has a point within ``max(0.05 x extent, 5 mm)``, ``extent`` the larger of the two clouds' extents). With the
    object's symmetry rotations ``sym_R [S, 3, 3]`` (model frame) the largest over them (the surface a symmetry
    maps counts as shared); the yardstick passes none: a can seen from two sides shares no surface point, and what
    its far side looks like is not in the reference. Up to ``max_points`` points per view (seeded)."""
    from cogpose.eval.overlap import gt_overlap_masks

    if query.pose is None or reference.pose is None:
        raise InputError(f"{query.name or 'query'} / {reference.name or 'reference'}: view_overlap needs GT poses")
    rng = np.random.default_rng(seed)
    clouds = []
    for v in (query, reference):
        pts = v.points()[0].astype(np.float64)
        if len(pts) > max_points:
            pts = pts[rng.choice(len(pts), max_points, replace=False)]
        clouds.append(pts)
    extent = max(2 * float(np.linalg.norm(c - c.mean(0), axis=1).max()) if len(c) else 0.0 for c in clouds)
    thr = max(0.05 * extent, 5.0)
    syms = np.eye(3)[None] if sym_R is None or len(sym_R) == 0 else np.asarray(sym_R, dtype=np.float64)
    syms = syms[:: max(1, math.ceil(len(syms) / 72))]  # a continuous symmetry: every 5 deg is enough here
    best = 0.0
    T_r_inv = np.linalg.inv(np.asarray(reference.pose, dtype=np.float64))
    for S in syms:
        Ts = np.eye(4)
        Ts[:3, :3] = S
        oq, orf = gt_overlap_masks(clouds[0], clouds[1], np.asarray(query.pose, dtype=np.float64) @ Ts @ T_r_inv, thr)
        best = max(best, 0.5 * (float(oq.mean()) + float(orf.mean())) if len(oq) and len(orf) else 0.0)
    return best


def overlap_label(x: float, bins: Sequence[tuple[float, float]] = OVERLAP_BINS) -> str:
    """The :data:`OVERLAP_BINS` label (``"0.0-0.1"`` ...) of a shared-surface value."""
    for lo, hi in bins:
        if lo <= x < hi:
            return f"{lo:.1f}-{min(hi, 1.0):.1f}"
    raise InputError(f"overlap: {x} outside [0, 1]")


def overlap_summary(records: Sequence[Mapping[str, Any]], top_k: int = 3,
                    bins: Sequence[tuple[float, float]] = OVERLAP_BINS) -> list[dict]:
    """Per shared-surface bin (records with ``gt_overlap``; + an ``all`` row): ``pairs``, ``top1`` (pairs under 10
    deg), ``topk`` (pairs with one of the first ``top_k`` alternatives under 10 deg, ``alt_rot_err_deg``),
    ``flagged`` (pairs flagged ``ambiguous``), ``flagged_solved`` / ``solved`` (flags among the pairs under 10 deg)."""
    rows = []
    have = [r for r in records if r.get("gt_overlap") is not None]
    for lab in [overlap_label(lo, bins) for lo, _ in bins] + ["all"]:
        rs = [r for r in have if lab == "all" or overlap_label(r["gt_overlap"], bins) == lab]
        if not rs:
            continue
        solved = [r for r in rs if r["rot_err_deg"] < 10]
        rows.append({
            "bin": lab, "pairs": len(rs), "top1": len(solved),
            "topk": sum(min((r.get("alt_rot_err_deg") or [r["rot_err_deg"]])[:top_k]) < 10 for r in rs),
            "flagged": sum(bool(r.get("ambiguous")) for r in rs),
            "solved": len(solved), "flagged_solved": sum(bool(r.get("ambiguous")) for r in solved),
        })  # fmt: skip
    return rows


def pool_records(*record_lists: Iterable[Mapping[str, Any]]) -> list[dict]:
    """Records of one method over several draws, each pair once (by ``"id"``; the first record of an id is kept).

    Draws of the yardstick share pairs (five draws of 40 pairs per bin hold ~176 distinct pairs at 90-120 deg),
    and a method's record of a pair does not depend on the draw (its seed is fixed), so pooling counts each pair
    once instead of weighting the shared ones more."""
    seen: dict[str, dict] = {}
    for recs in record_lists:
        for r in recs:
            if "id" not in r:
                raise InputError(f"records: a record without an 'id' (keys {sorted(r)})")
            seen.setdefault(str(r["id"]), dict(r))
    return list(seen.values())


def sign_test_p(k: int, n: int) -> float:
    r"""Two-sided exact sign test: the probability, if each of ``n`` discordant pairs were a fair coin, of a split
    at least as uneven as ``k`` vs ``n - k``: :math:`\min(1, 2 \sum_{i \le \min(k, n-k)} \binom{n}{i} 2^{-n})`
    (1.0 for ``n = 0``)."""
    if n < 0 or not 0 <= k <= n:
        raise InputError(f"sign_test_p: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 1.0
    m = min(k, n - k)
    tail = sum(math.comb(n, i) for i in range(m + 1)) / 2.0**n
    return float(min(1.0, 2.0 * tail))


def paired_comparison(
    records_a: Sequence[Mapping[str, Any]],
    records_b: Sequence[Mapping[str, Any]],
    bins: Sequence[tuple[float, float]] = WIDE_BINS,
    threshold_deg: float = 10.0,
) -> list[dict]:
    """Methods A and B pair by pair on the pairs both have records of (matched by ``"id"``), per bin + ``all``.

    A pair counts as solved when its ``rot_err_deg`` is under ``threshold_deg`` (a missing or non-finite error is
    a failure). Row: ``bin, pairs, a, b`` (pairs solved by each), ``only_a, only_b`` (solved by one of them only)
    and ``p``, the two-sided :func:`sign_test_p` of ``only_a`` vs ``only_b``: small when the split of the pairs
    that only one method solves is unlikely under "equally good". Bins without common pairs are left out.
    """
    def solved(r: Mapping[str, Any]) -> bool:
        e = r.get("rot_err_deg")
        return e is not None and math.isfinite(float(e)) and float(e) < threshold_deg

    a_by = {str(r["id"]): r for r in records_a}
    b_by = {str(r["id"]): r for r in records_b}
    common = [i for i in a_by if i in b_by]
    rows = []
    for lab in [bin_label(b) for b in bins] + ["all"]:
        ids = [i for i in common if lab == "all" or a_by[i].get("bin") == lab]
        if not ids:
            continue
        sa = [solved(a_by[i]) for i in ids]
        sb = [solved(b_by[i]) for i in ids]
        only_a = sum(x and not y for x, y in zip(sa, sb))
        only_b = sum(y and not x for x, y in zip(sa, sb))
        rows.append({"bin": lab, "pairs": len(ids), "a": int(sum(sa)), "b": int(sum(sb)), "only_a": only_a,
                     "only_b": only_b, "p": sign_test_p(only_a, only_a + only_b)})  # fmt: skip
    return rows


def plot_error_vs_rotation(per_method: Mapping[str, Sequence[Mapping[str, Any]]], path: str | Path,
                           title: str = "rotation error vs GT relative rotation") -> Path:
    """One panel: for each method the median rotation error per 15-deg GT-rotation bin (line) over the pairs
    (dots), and a second panel with the share of pairs under 10 deg per yardstick bin."""
    from cogpose.eval.analysis import _plt, _save

    plt = _plt()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.8))
    edges = np.arange(0, 181, 15)
    cmap = plt.get_cmap("tab10" if len(per_method) <= 10 else "tab20")
    for k, (name, recs) in enumerate(per_method.items()):
        col = cmap(k % cmap.N)
        g = np.array([r["rotation_deg"] for r in recs])
        e = np.array([r["rot_err_deg"] for r in recs])
        ax.scatter(g, e, s=6, alpha=0.25, color=col)
        mids, meds = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (g >= lo) & (g < hi)
            if sel.any():
                mids.append(0.5 * (lo + hi))
                meds.append(np.median(e[sel]))
        ax.plot(mids, meds, "-o", ms=3, color=col, label=name)
        rows = [r for r in bin_summary(recs) if r["bin"] != "all"]
        xs = np.arange(len(rows)) + (k - len(per_method) / 2) * 0.8 / max(len(per_method), 1)
        ax2.bar(xs, [r["under_10"] for r in rows], width=0.8 / max(len(per_method), 1), color=col, label=name)
        ax2.set_xticks(np.arange(len(rows)), [r["bin"] for r in rows])
    ax.set_xlabel("GT relative rotation (deg)")
    ax.set_ylabel("rotation error (deg, symmetry-aware)")
    ax.set_xlim(0, 180)
    ax.set_ylim(0, 180)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    ax2.set_xlabel("GT relative rotation bin (deg)")
    ax2.set_ylabel("share of pairs under 10 deg")
    ax2.set_ylim(0, 1)
    ax2.grid(alpha=0.3, axis="y")
    return _save(fig, path, dpi=110)


def score_calibration(records: Sequence[Mapping[str, Any]], n_bins: int = 5) -> dict:
    """Share of correct poses per pose-score bin from per-pair records ``{"score", "rot_err_deg"}``.

    Bins are quantiles of the scores (equal counts), so every bin is populated. Returns ``{"edges",
    "count", "under_10", "under_30", "mean_score"}``: a calibrated score has ``under_10`` rising with the bin.
    """
    recs = [r for r in records if r.get("score") is not None and math.isfinite(float(r["score"]))]
    if not recs:
        raise InputError("records: no pose scores (run benchmarks/bench_wide.py with this version)")
    sc = np.array([float(r["score"]) for r in recs])
    err = np.array([float(r["rot_err_deg"]) for r in recs])
    edges = np.unique(np.quantile(sc, np.linspace(0, 1, n_bins + 1)))
    out: dict[str, list] = {"edges": edges.tolist(), "count": [], "under_10": [], "under_30": [], "mean_score": []}
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (sc >= lo) & ((sc < hi) if k < len(edges) - 2 else (sc <= hi))
        out["count"].append(int(sel.sum()))
        out["under_10"].append(float((err[sel] < 10).mean()) if sel.any() else None)
        out["under_30"].append(float((err[sel] < 30).mean()) if sel.any() else None)
        out["mean_score"].append(float(sc[sel].mean()) if sel.any() else None)
    return out


def plot_score_calibration(cal: Mapping[str, Any], path: str | Path, title: str = "pose score calibration") -> Path:
    """Bars: share of pairs under 10 / 30 deg per score bin (labelled by the bin's score range)."""
    from cogpose.eval.analysis import _plt, _save

    plt = _plt()
    edges = cal["edges"]
    labels = [f"{a:.2f}-{b:.2f}\n(n={n})" for a, b, n in zip(edges[:-1], edges[1:], cal["count"])]
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(x - 0.2, [v or 0 for v in cal["under_10"]], 0.4, label="< 10 deg")
    ax.bar(x + 0.2, [v or 0 for v in cal["under_30"]], 0.4, label="< 30 deg")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_xlabel("pose score bin")
    ax.set_ylabel("share of pairs")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3, axis="y")
    ax.legend()
    ax.set_title(title)
    return _save(fig, path, dpi=110)
