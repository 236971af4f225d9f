"""The paper's analyses as plots (``cogpose analyze``): refinement, confidence, symmetry.

* :func:`refinement_sweep` + :func:`plot_refinement` - paper Fig. "Performance vs runtime": COG evaluated with
  ``t`` = 0, 1, 2, 3 fine refinement iterations (model option ``refine_iters``; t = 0 is the coarse pose only) on
  the same pairs; AR against mean time per pair, and AR against t.
* :func:`confidence_statistics` + :func:`plot_confidence` - supplementary "Confidence Analysis": for every point
  of both views, its nearest neighbour in the other view after GT alignment gives a geometric distance (mm,
  plotted on a log scale) and, where the method exposes per-point semantic features, a semantic cosine distance
  ``1 - cos(f_i, f_nn)``; both are averaged in bins of predicted confidence. Inputs are the ``points/*.npz``
  files the eval runner saves for methods with confidences.
* :func:`symmetry_rows` + :func:`plot_symmetry` - supplementary "Symmetry Analysis": per-object AR against the
  object's mean GT overlap ratio of its pairs, symmetric objects (``models_info`` symmetries) marked apart, one
  series per evaluation folder.

All plots are PNG written with matplotlib's Agg backend.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cogpose.errors import InputError

__all__ = [
    "refinement_sweep",
    "plot_refinement",
    "load_point_files",
    "confidence_statistics",
    "plot_confidence",
    "symmetry_rows",
    "plot_symmetry",
]


def _plt():
    from cogpose.errors import require

    matplotlib = require("matplotlib", "vis")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path, dpi: float | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


# --------------------------------------------------------------------------------------------- refinement
def refinement_sweep(
    dataset: str | Path,
    out: str | Path,
    iters: Sequence[int] = (0, 1, 2, 3),
    method: str = "cog",
    checkpoint: str | Path | None = None,
    pairs: str | Path | None = None,
    limit: int | None = None,
    masks: str | Path = "gt",
    metrics: Sequence[str] | None = None,
    option_name: str = "refine_iters",
    method_options: dict | None = None,
    progress: bool = True,
) -> list[dict]:
    """Evaluate ``method`` once per refinement count ``t`` (into ``OUT/t<t>/``, resumable) on the same pairs.

    Returns ``[{"t", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "time_per_pair", "n_pairs", "n_failed"}]`` (also
    written to ``OUT/refinement.json``).
    """
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import make_pairs, read_pairs, write_pairs
    from cogpose.eval.runner import evaluate

    its = [int(t) for t in iters]
    if not its or any(t < 0 for t in its):
        raise InputError(f"iters: expected non-negative integers, got {list(iters)}")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    ds = BopDataset(dataset)
    pairs_path = out_dir / "pairs.json"
    if pairs is not None:
        write_pairs(pairs_path, read_pairs(pairs))
    elif not pairs_path.is_file():
        write_pairs(pairs_path, make_pairs(ds, progress=progress))
    rows = []
    for t in its:
        opts = {**(method_options or {}), option_name: t}
        run = evaluate(ds.root, method, out_dir / f"t{t}", pairs=pairs_path, masks=masks, checkpoint=checkpoint,
                       limit=limit, method_options=opts, split=ds.split, metrics=metrics, progress=progress)  # fmt: skip
        s = run.scores
        ar = s["AR"] if s.get("AR") is not None else s.get("AR_mean_of_computed")
        rows.append({"t": t, "AR": ar, **{k: s.get(k) for k in ("AR_VSD", "AR_MSSD", "AR_MSPD")},
                     "time_per_pair": s.get("time_per_pair"), "n_pairs": s["n_pairs"], "n_failed": s["n_failed"]})  # fmt: skip
    (out_dir / "refinement.json").write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return rows


def plot_refinement(rows: Sequence[dict], path: str | Path, title: str = "Performance vs runtime") -> Path:
    """Left: AR (%) vs mean time per pair (s) with each point labelled ``t=..``; right: AR vs ``t``."""
    plt = _plt()
    rows = sorted([r for r in rows if r.get("AR") is not None], key=lambda r: r["t"])
    if not rows:
        raise InputError("refinement: no scored runs to plot")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.8), dpi=120)
    ts = [r["t"] for r in rows]
    ar = [100 * r["AR"] for r in rows]
    tm = [r["time_per_pair"] or 0.0 for r in rows]
    a1.plot(tm, ar, "-o", color="tab:blue")
    for t, x, y in zip(ts, tm, ar):
        a1.annotate(f"t={t}", (x, y), textcoords="offset points", xytext=(5, -12), fontsize=9)
    a1.set_xlabel("mean time per pair [s]")
    a1.set_ylabel("AR [%]")
    a1.set_title(title)
    a1.grid(alpha=0.3)
    for key, style in (("AR_VSD", "--s"), ("AR_MSSD", "--^"), ("AR_MSPD", "--v")):
        vals = [r.get(key) for r in rows]
        if all(v is not None for v in vals):
            a2.plot(ts, [100 * v for v in vals], style, label=key.replace("_", " "), alpha=0.7)
    a2.plot(ts, ar, "-o", color="black", label="AR")
    a2.set_xlabel("refinement iterations t")
    a2.set_ylabel("[%]")
    a2.set_xticks(ts)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------- confidence
def load_point_files(sources: Sequence[str | Path]) -> list[dict]:
    """Per-pair arrays from eval folders (their ``points/*.npz``) or single ``.npz`` files."""
    files: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            d = p / "points" if (p / "points").is_dir() else p
            files += sorted(d.glob("*.npz"))
        elif p.is_file() and p.suffix == ".npz":
            files.append(p)
        else:
            raise InputError(f"{p}: neither an eval folder with points/*.npz nor an .npz file")
    if not files:
        raise InputError(f"{', '.join(map(str, sources))}: no per-pair point files (run cogpose eval with a method "
                         "that predicts confidences)")  # fmt: skip
    out = []
    for f in files:
        with np.load(f) as z:
            out.append({k: z[k] for k in z.files} | {"file": str(f)})
    return out


def _cosine_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    return 1.0 - np.sum(a * b, axis=-1) / np.maximum(na * nb, 1e-12)


def confidence_statistics(pairs: Sequence[dict], n_bins: int = 10) -> dict:
    """Binned means of the nearest-neighbour geometric / semantic distance per predicted-confidence bin.

    Each pair dict holds ``points_query [N, 3]``, ``points_reference [M, 3]`` (own camera frames, mm),
    ``conf_query [N]``, ``conf_reference [M]``, ``T_q_r_gt [4, 4]`` and optionally ``semantic_query [N, d]``,
    ``semantic_reference [M, d]``. Returns ``{"edges", "count", "geo_mean", "geo_median", "sem_mean", "sem_count",
    "n_points", "n_pairs"}`` (lists per bin; ``None`` where a bin is empty).
    """
    from cogpose.eval.overlap import nn_distances

    if n_bins < 1:
        raise InputError(f"bins: must be >= 1, got {n_bins}")
    confs, geos, sems, sem_conf = [], [], [], []
    for p in pairs:
        T = np.asarray(p["T_q_r_gt"], dtype=np.float64)
        pq = np.asarray(p["points_query"], dtype=np.float64)
        pr_q = np.asarray(p["points_reference"], dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        dq, iq = nn_distances(pq, pr_q)
        dr, ir = nn_distances(pr_q, pq)
        cq, cr = np.asarray(p["conf_query"], dtype=np.float64), np.asarray(p["conf_reference"], dtype=np.float64)
        confs += [cq, cr]
        geos += [dq, dr]
        if "semantic_query" in p and "semantic_reference" in p:
            fq, fr = np.asarray(p["semantic_query"], dtype=np.float64), np.asarray(p["semantic_reference"], dtype=np.float64)
            if len(fq) == len(pq) and len(fr) == len(pr_q):
                sems += [_cosine_distance(fq, fr[iq]), _cosine_distance(fr, fq[ir])]
                sem_conf += [cq, cr]
    conf = np.concatenate(confs) if confs else np.zeros(0)
    geo = np.concatenate(geos) if geos else np.zeros(0)
    edges = np.linspace(0.0, 1.0, n_bins + 1)

    def binned(c: np.ndarray, v: np.ndarray, fn) -> tuple[list, list]:
        b = np.clip(np.digitize(c, edges[1:-1]), 0, n_bins - 1)
        vals, counts = [], []
        for i in range(n_bins):
            x = v[(b == i) & np.isfinite(v)]
            counts.append(int(x.size))
            vals.append(float(fn(x)) if x.size else None)
        return vals, counts

    geo_mean, count = binned(conf, geo, np.mean)
    geo_median, _ = binned(conf, geo, np.median)
    out = {"edges": edges.tolist(), "count": count, "geo_mean": geo_mean, "geo_median": geo_median,
           "sem_mean": None, "sem_count": None, "n_points": int(conf.size), "n_pairs": len(pairs)}  # fmt: skip
    if sems:
        out["sem_mean"], out["sem_count"] = binned(np.concatenate(sem_conf), np.concatenate(sems), np.mean)
    return out


def plot_confidence(stats: dict, path: str | Path, title: str = "confidence vs nearest-neighbour distance") -> Path:
    """Binned mean geometric distance (log y) and semantic cosine distance against predicted confidence."""
    plt = _plt()
    edges = np.asarray(stats["edges"])
    centers = 0.5 * (edges[:-1] + edges[1:])
    has_sem = stats.get("sem_mean") is not None
    fig, axes = plt.subplots(1, 2 if has_sem else 1, figsize=(9 if has_sem else 5, 3.8), dpi=120, squeeze=False)
    a1 = axes[0, 0]
    g = np.array([np.nan if v is None else max(v, 1e-3) for v in stats["geo_mean"]])
    gm = np.array([np.nan if v is None else max(v, 1e-3) for v in stats["geo_median"]])
    a1.bar(centers, np.nan_to_num(g), width=(edges[1] - edges[0]) * 0.85, color="tab:blue", alpha=0.75, label="mean")
    a1.plot(centers, gm, "o-", color="tab:orange", label="median")
    a1.set_yscale("log")
    a1.set_xlabel("predicted confidence")
    a1.set_ylabel("NN geometric distance [mm] (log)")
    a1.set_title(f"{title}\n{stats['n_pairs']} pairs, {stats['n_points']} points", fontsize=9)
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3, which="both")
    if has_sem:
        a2 = axes[0, 1]
        s = np.array([np.nan if v is None else v for v in stats["sem_mean"]])
        a2.bar(centers, np.nan_to_num(s), width=(edges[1] - edges[0]) * 0.85, color="tab:green", alpha=0.75)
        a2.set_xlabel("predicted confidence")
        a2.set_ylabel("NN semantic cosine distance")
        a2.grid(alpha=0.3)
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------- symmetry
def symmetry_rows(run_dir: str | Path) -> list[dict]:
    """Per-object ``{"obj_id", "AR", "overlap", "symmetric", "n_pairs"}`` from an eval folder's ``scores.json``."""
    p = Path(run_dir) / "scores.json"
    if not p.is_file():
        raise InputError(f"{run_dir}: no scores.json (run cogpose eval first)")
    scores = json.loads(p.read_text(encoding="utf-8"))
    rows = []
    for o, r in sorted(scores.get("per_object", {}).items(), key=lambda kv: int(kv[0])):
        if r.get("AR") is None or r.get("overlap") is None:
            continue
        rows.append({"obj_id": int(o), "AR": float(r["AR"]), "overlap": float(r["overlap"]),
                     "symmetric": bool(r.get("symmetric", False)), "n_pairs": int(r.get("n_pairs", r.get("n_targets", 0)))})  # fmt: skip
    return rows


def plot_symmetry(series: dict[str, Sequence[dict]], path: str | Path, title: str = "per-object AR vs overlap") -> Path:
    """Scatter per object: mean GT overlap ratio (x) vs AR (y, %); circles = not symmetric, stars = symmetric;
    one colour per series (method / run)."""
    plt = _plt()
    if not any(series.values()):
        raise InputError("symmetry: no per-object rows with AR and overlap to plot")
    fig, ax = plt.subplots(figsize=(6, 4.4), dpi=120)
    for i, (name, rows) in enumerate(series.items()):
        col = plt.cm.tab10(i % 10)
        for sym, marker in ((False, "o"), (True, "*")):
            sel = [r for r in rows if r["symmetric"] == sym]
            if sel:
                ax.scatter([r["overlap"] for r in sel], [100 * r["AR"] for r in sel], marker=marker, s=90 if sym else 45,
                           color=col, label=f"{name} ({'symmetric' if sym else 'not symmetric'})", zorder=3)  # fmt: skip
        for r in rows:
            ax.annotate(str(r["obj_id"]), (r["overlap"], 100 * r["AR"]), textcoords="offset points", xytext=(4, 3), fontsize=7)
    ax.set_xlabel("mean GT overlap ratio of the object's pairs")
    ax.set_ylabel("AR [%]")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(-2, 102)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)
