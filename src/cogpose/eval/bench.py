"""``cogpose bench``: several methods on the same pairs in one process, a table like the paper's Table 1.

Every method is run by the eval runner (:func:`cogpose.eval.runner.evaluate`) into ``OUT/<method>/`` on the pairs
of ``OUT/pairs.json`` (the given pairs file, or the default protocol's, made once), so a bench is resumable method
by method and pair by pair. A method that cannot run here - an optional dependency missing
(:class:`~cogpose.errors.DependencyError`, or its module absent) or a checkpoint missing
(:class:`~cogpose.errors.CheckpointError`) - is listed as skipped with the reason.

Columns (all from the same run on the same machine):

* ``AR_VSD``, ``AR_MSSD``, ``AR_MSPD``, ``AR``: BOP19 scores of the method's results CSV (``cogpose score``);
  VSD only when every target image has depth.
* ``rot. err. median``: median over the pairs of the symmetry-aware rotation error of the query object pose,
  ``min_S angle(R_est, R_gt S)`` over the model's ``models_info`` symmetries (failed pairs count as 180 deg);
  ``<10 deg`` / ``<30 deg``: fraction of pairs under that error; ``any of top 3 <10 deg``: fraction of pairs
  where one of the first three ``PoseResult.alternatives`` is under 10 deg (the returned pose for methods without
  alternatives); ``flagged ambiguous``: fraction of pairs the method flags ``ambiguous``
  (:mod:`cogpose.inference.ambiguity`).
* ``time/pair``: mean wall-clock seconds of ``method.estimate`` per pair (views already loaded).
* Binned tables (by the pair's GT relative rotation 0-30, 30-60, 60-90, >90 deg, and by its GT overlap ratio
  <0.3, 0.3-0.6, >0.6): the same accuracy columns over the pairs of each bin. There the AR columns are per-pair
  recalls (each estimate against its own GT instance, averaged over the BOP19 thresholds), which equal the BOP
  AR whenever every target has one instance (BOP's matching can otherwise pair an estimate with another
  instance of the same object).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cogpose.errors import CheckpointError, DependencyError, InputError
from cogpose.io import atomic_write_text

__all__ = [
    "ROTATION_BINS",
    "OVERLAP_BINS",
    "BenchResult",
    "run_bench",
    "summarize",
    "bin_rows",
    "bench_markdown",
    "plot_runtime_vs_ar",
]

#: (label, low, high) with low <= x < high.
ROTATION_BINS: tuple[tuple[str, float, float], ...] = (("0-30", 0.0, 30.0), ("30-60", 30.0, 60.0),
                                                       ("60-90", 60.0, 90.0), (">90", 90.0, math.inf))  # fmt: skip
OVERLAP_BINS: tuple[tuple[str, float, float], ...] = (("<0.3", 0.0, 0.3), ("0.3-0.6", 0.3, 0.6), (">0.6", 0.6, math.inf))
_FAILED_ERR = 180.0
_COLS = ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR")


@dataclass
class BenchResult:
    """Rows of the bench (one dict per method that ran), binned rows, skipped methods and written files."""

    rows: list[dict]
    binned: dict[str, list[dict]]
    skipped: dict[str, str]
    files: dict[str, Path] = field(default_factory=dict)


def _pair_accuracy(records: Sequence[dict]) -> dict:
    errs = np.array([_FAILED_ERR if r.get("status") != "ok" or r.get("rot_err_sym_deg") is None else float(r["rot_err_sym_deg"])
                     for r in records], dtype=np.float64)  # fmt: skip
    out: dict[str, Any] = {"n_pairs": len(records), "n_failed": sum(1 for r in records if r.get("status") != "ok")}
    out["rot_err_median"] = float(np.median(errs)) if len(errs) else None
    out["under_10"] = float(np.mean(errs < 10.0)) if len(errs) else None
    out["under_30"] = float(np.mean(errs < 30.0)) if len(errs) else None
    # the ambiguous flag (cogpose.inference.ambiguity) and whether any of the top 3 alternatives is right
    out["flagged"] = float(np.mean([bool(r.get("ambiguous")) for r in records])) if len(errs) else None
    top3 = [min(r["alt_rot_err_sym_deg"][:3]) < 10.0 if r.get("alt_rot_err_sym_deg") else e < 10.0
            for r, e in zip(records, errs)]  # fmt: skip
    out["top3_under_10"] = float(np.mean(top3)) if len(errs) else None
    return out


def summarize(name: str, scores: dict, records: Sequence[dict]) -> dict:
    """One table row from a method's ``scores.json`` and ``pairs_results.jsonl`` records."""
    row: dict[str, Any] = {"method": name}
    for c in _COLS:
        row[c] = scores.get(c)
    if row["AR"] is None:
        row["AR"] = scores.get("AR_mean_of_computed")
    row.update(_pair_accuracy(records))
    row["time_per_pair"] = scores.get("time_per_pair")
    for k in ("overlap_iou", "ent", "delta_marginal"):
        row[k] = scores.get(k)
    return row


def bin_rows(name: str, records: Sequence[dict], key: str, bins: Sequence[tuple[str, float, float]]) -> list[dict]:
    """Per-bin rows of one method: pairs whose ``record[key]`` falls in the bin (pairs without it are left out)."""
    out = []
    for label, lo, hi in bins:
        sel = [r for r in records if r.get(key) is not None and lo <= float(r[key]) < hi]
        row: dict[str, Any] = {"method": name, "bin": label}
        for m, c in (("vsd", "AR_VSD"), ("mssd", "AR_MSSD"), ("mspd", "AR_MSPD")):
            v = [r[f"ar_{m}"] for r in sel if r.get(f"ar_{m}") is not None]
            row[c] = float(np.mean(v)) if v else None
        v = [r["ar"] for r in sel if r.get("ar") is not None]
        row["AR"] = float(np.mean(v)) if v else None
        row.update(_pair_accuracy(sel))
        ts = [float(r["time"]) for r in sel if r.get("status") == "ok"]
        row["time_per_pair"] = float(np.mean(ts)) if ts else None
        out.append(row)
    return out


def _fmt(x: Any, pct: bool = False, nd: int = 1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{100 * x:.{nd}f}" if pct else f"{x:.{nd}f}"


def _md_rows(rows: Sequence[dict], with_bin: bool) -> list[str]:
    head = ["method"] + (["bin"] if with_bin else []) + ["pairs", "failed", "AR VSD", "AR MSSD", "AR MSPD", "AR",
                                                          "rot. err. median [deg]", "<10 deg", "<30 deg",
                                                          "any of top 3 <10 deg", "flagged ambiguous", "time/pair [s]"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|---|" + ("---|" if with_bin else "") + "---:|" * (len(head) - 1 - with_bin)]
    for r in rows:
        cells = [r["method"]] + ([r["bin"]] if with_bin else []) + [str(r["n_pairs"]), str(r["n_failed"])]
        cells += [_fmt(r.get(c), pct=True) for c in _COLS]
        cells += [_fmt(r.get("rot_err_median")), _fmt(r.get("under_10"), pct=True), _fmt(r.get("under_30"), pct=True),
                  _fmt(r.get("top3_under_10"), pct=True), _fmt(r.get("flagged"), pct=True),
                  _fmt(r.get("time_per_pair"), nd=3)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def bench_markdown(result: BenchResult, title: str = "cogpose bench", command: str | None = None) -> str:
    """The bench tables as markdown (AR, recalls and fractions in %)."""
    lines = [f"# {title}", ""]
    if command:
        lines += ["```", command, "```", ""]
    lines += _md_rows(result.rows, False)
    if result.skipped:
        lines += ["", "Skipped: " + "; ".join(f"{k} ({v})" for k, v in result.skipped.items())]
    titles = {"rotation": "By GT relative rotation of the pair (deg)", "overlap": "By GT overlap ratio of the pair"}
    for key, rows in result.binned.items():
        lines += ["", f"## {titles.get(key, key)}", "", *_md_rows(rows, True)]
    lines += ["", "AR, recalls and fractions in %. Binned AR columns are per-pair recalls (estimate vs its own GT "
              "instance). Rotation errors are symmetry-aware; failed pairs count as 180 deg."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, result: BenchResult) -> None:
    cols = ["section", "method", "bin", "n_pairs", "n_failed", *_COLS, "rot_err_median", "under_10", "under_30",
            "time_per_pair", "overlap_iou", "ent", "delta_marginal"]  # fmt: skip
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in result.rows:
        w.writerow({"section": "all", "bin": "all", **{k: ("" if v is None else v) for k, v in r.items()}})
    for sec, rows in result.binned.items():
        for r in rows:
            w.writerow({"section": sec, **{k: ("" if v is None else v) for k, v in r.items()}})
    for name, reason in result.skipped.items():
        w.writerow({"section": "skipped", "method": name, "bin": reason})
    atomic_write_text(buf.getvalue(), path)


def plot_runtime_vs_ar(rows: Sequence[dict], path: str | Path, title: str = "runtime vs AR") -> Path:
    """Scatter of mean time per pair (s, log x) vs AR (%) with one labelled point per method -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r["method"], r["time_per_pair"], r["AR"]) for r in rows if r.get("time_per_pair") and r.get("AR") is not None]
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=120)
    for i, (name, t, ar) in enumerate(pts):
        ax.scatter([t], [100 * ar], s=60, color=plt.cm.tab10(i % 10), zorder=3)
        ax.annotate(name, (t, 100 * ar), textcoords="offset points", xytext=(6, 5 if i % 2 == 0 else -13), fontsize=9)
    ax.set_xscale("log")
    from matplotlib.ticker import FormatStrFormatter

    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.tick_params(axis="x", which="minor", labelsize=7)
    ax.set_xlabel("mean time per pair [s] (log)")
    ax.set_ylabel("AR [%]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if pts:
        ars = [100 * p[2] for p in pts]
        ax.set_ylim(max(0.0, min(ars) - 10), min(100.0, max(ars) + 10) + 1e-6)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _method_name(m: Any) -> str:
    return m if isinstance(m, str) else str(getattr(m, "name", type(m).__name__))


def run_bench(
    dataset: str | Path,
    methods: Sequence[str | Any],
    out: str | Path,
    pairs: str | Path | None = None,
    limit: int | None = None,
    masks: str | Path = "gt",
    checkpoint: str | Path | None = None,
    split: str | None = None,
    metrics: Sequence[str] | None = None,
    method_options: dict[str, dict] | None = None,
    progress: bool = True,
    restart: bool = False,
    command: str | None = None,
    batch_size: int = 1,
) -> BenchResult:
    """Run ``methods`` (names or method objects) on the same pairs; write ``OUT/bench.{md,csv,json}`` and
    ``OUT/runtime_vs_ar.png`` (module docstring). ``batch_size``: :func:`~cogpose.eval.runner.evaluate`'s."""
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import make_pairs, read_pairs, write_pairs
    from cogpose.eval.runner import PAIRS_RESULTS, evaluate, read_jsonl

    if not methods:
        raise InputError("methods: give at least one method")
    names = [_method_name(m) for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"methods: a method is listed twice ({', '.join(names)})")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    ds = BopDataset(dataset, split=split)
    pairs_path = out_dir / "pairs.json"
    if pairs is not None:
        write_pairs(pairs_path, read_pairs(pairs))
    elif not pairs_path.is_file():
        write_pairs(pairs_path, make_pairs(ds, progress=progress))
    rows, skipped = [], {}
    binned: dict[str, list[dict]] = {"rotation": [], "overlap": []}
    for m, name in zip(methods, names):
        opts = dict((method_options or {}).get(name, {}))
        try:
            run = evaluate(ds.root, m, out_dir / name, pairs=pairs_path, masks=masks,
                           checkpoint=checkpoint if name.startswith("cog") and isinstance(m, str) else None,
                           limit=limit, method_options=opts, split=ds.split, metrics=metrics, progress=progress,
                           restart=restart, batch_size=batch_size)  # fmt: skip
        except (DependencyError, CheckpointError) as exc:
            skipped[name] = f"{type(exc).__name__}: {exc}"
            continue
        except ImportError as exc:  # the method's module itself is not available
            skipped[name] = f"not installed: {exc}"
            continue
        records = read_jsonl(run.out_dir / PAIRS_RESULTS)
        rows.append(summarize(name, run.scores, records))
        binned["rotation"] += bin_rows(name, records, "gt_rotation_deg", ROTATION_BINS)
        binned["overlap"] += bin_rows(name, records, "overlap", OVERLAP_BINS)
    result = BenchResult(rows, binned, skipped)
    title = f"cogpose bench on {Path(ds.root).name}"
    files = {"markdown": out_dir / "bench.md", "csv": out_dir / "bench.csv", "json": out_dir / "bench.json",
             "plot": out_dir / "runtime_vs_ar.png"}  # fmt: skip
    files["markdown"].write_text(bench_markdown(result, title, command), encoding="utf-8")
    _write_csv(files["csv"], result)
    files["json"].write_text(json.dumps({"rows": rows, "binned": binned, "skipped": skipped}, indent=2) + "\n",
                             encoding="utf-8")  # fmt: skip
    plot_runtime_vs_ar(rows, files["plot"], title=f"{title}: runtime vs AR")
    result.files = files
    return result
