"""Training curves of a run folder (``metrics.csv`` + ``val_metrics.csv``) as one PNG (matplotlib, Agg)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from cogpose.errors import InputError
from cogpose.train.logging import METRICS_CSV, VAL_CSV, read_metrics

#: columns never plotted as curves
_SKIP = {"step", "epoch", "time", "wall_s", "time_data_s", "time_step_s"}


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Moving average ignoring NaNs (window 1 = raw)."""
    if window <= 1 or y.size < 2:
        return y
    ok = np.isfinite(y)
    yv = np.where(ok, y, 0.0)
    k = np.ones(window)
    num = np.convolve(yv, k, mode="full")[: y.size]
    den = np.convolve(ok.astype(float), k, mode="full")[: y.size]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _training_metrics(run_dir: Path) -> dict[str, list[float]]:
    """The training columns of a run folder, with a clear error when it has none."""
    train_csv = run_dir / METRICS_CSV
    if not train_csv.is_file():
        raise InputError(f"RUN_DIR '{run_dir}': no {METRICS_CSV} (is it a `cogpose train` run folder?)")
    tr = read_metrics(train_csv)
    if not tr.get("step"):
        raise InputError(f"RUN_DIR '{run_dir}': {METRICS_CSV} holds no rows yet")
    return tr


def _save(fig, out: Path) -> Path:
    """Lay out, write (creating the folder) and close a figure; returns ``out``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_training(
    run_dir: str | Path,
    out: str | Path | None = None,
    keys: Sequence[str] | None = None,
    smooth: int = 0,
) -> Path:
    """Write ``<run_dir>/training_curves.png`` (or ``out``): one panel per logged training term and per
    validation metric, raw values faint and a moving average on top. Returns the PNG path.

    ``keys`` restricts the training panels; ``smooth`` is the moving-average window (0 = automatic: ~1/50 of
    the steps).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    tr = _training_metrics(run_dir)
    va = read_metrics(run_dir / VAL_CSV)
    steps = np.asarray(tr["step"])
    names = [k for k in tr if k not in _SKIP and np.isfinite(np.asarray(tr[k])).any()]
    if keys:
        missing = [k for k in keys if k not in tr]
        if missing:
            raise InputError(f"keys: {', '.join(missing)} not in {METRICS_CSV} (have: {', '.join(names)})")
        names = list(keys)
    # the total loss first, then the other terms, then lr
    names.sort(key=lambda k: (k != "loss", k == "lr", k))
    val_names = [k for k in va if k not in _SKIP and k != "n_pairs" and np.isfinite(np.asarray(va[k])).any()]
    panels = [("train", k) for k in names] + [("val", k) for k in val_names]
    ncols = 4 if len(panels) > 6 else max(1, min(3, len(panels)))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 2.9 * nrows), squeeze=False)
    window = smooth if smooth > 0 else max(1, len(steps) // 50)
    for ax, (src, k) in zip(axes.flat, panels):
        if src == "train":
            y = np.asarray(tr[k], dtype=float)
            ax.plot(steps, y, color="tab:blue", alpha=0.25 if window > 1 else 1.0, lw=0.8)
            if window > 1:
                ax.plot(steps, _smooth(y, window), color="tab:blue", lw=1.5)
            ax.set_title(k, fontsize=9)
        else:
            vs = np.asarray(va["step"])
            ax.plot(vs, np.asarray(va[k], dtype=float), "o-", color="tab:orange", ms=3)
            ax.set_title(f"val: {k}", fontsize=9)
        if k == "lr" or (k.startswith("loss") and np.nanmin(np.asarray(tr.get(k, [1.0]), dtype=float)) > 0):
            ax.set_yscale("log")
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"{run_dir.name}: {int(steps.max())} steps", fontsize=10)
    return _save(fig, Path(out) if out is not None else run_dir / "training_curves.png")


#: the panels of a run comparison when no keys are given (those present in at least one run are drawn)
COMPARE_KEYS = ("loss", "inlier_ratio", "coarse/match", "coarse/conf", "rot_err_deg")


def compare_training(
    run_dirs: Sequence[str | Path],
    out: str | Path,
    keys: Sequence[str] | None = None,
    smooth: int = 0,
    labels: Sequence[str] | None = None,
) -> Path:
    """Overlay the training curves of several runs: one panel per key, one smoothed line per run (x: step).

    ``keys`` default to :data:`COMPARE_KEYS`; each must be logged by at least one run (a run without it is
    left out of that panel). ``labels`` name the runs in the legend (default: the folder names). ``smooth`` is
    the moving-average window (0 = automatic: ~1/25 of the longest run). Returns the PNG path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dirs = [Path(d) for d in run_dirs]
    if len(dirs) < 2:
        raise InputError(f"RUN_DIR: a comparison needs at least two runs, got {len(dirs)}")
    if labels is not None and len(labels) != len(dirs):
        raise InputError(f"labels: {len(labels)} labels for {len(dirs)} runs")
    runs = [_training_metrics(d) for d in dirs]
    wanted = list(keys) if keys else list(COMPARE_KEYS)
    present = [k for k in wanted if any(k in tr and np.isfinite(np.asarray(tr[k])).any() for tr in runs)]
    if keys:
        missing = [k for k in keys if k not in present]
        if missing:
            raise InputError(f"keys: {', '.join(missing)} logged by none of the runs")
    if not present:
        raise InputError(f"none of {', '.join(wanted)} is logged by these runs; pass --keys")
    window = smooth if smooth > 0 else max(1, max(len(tr["step"]) for tr in runs) // 25)
    ncols = min(3, len(present))
    nrows = math.ceil(len(present) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.1 * nrows), squeeze=False)
    names = list(labels) if labels is not None else [d.name for d in dirs]
    for ax, k in zip(axes.flat, present):
        for i, (tr, name) in enumerate(zip(runs, names)):
            if k not in tr:
                continue
            y = np.asarray(tr[k], dtype=float)
            ax.plot(np.asarray(tr["step"]), _smooth(y, window), lw=1.4, color=f"C{i % 10}", label=name)
        if k.startswith("loss") and all(np.nanmin(np.asarray(tr[k], dtype=float)) > 0 for tr in runs if k in tr):
            ax.set_yscale("log")
        ax.set_title(k, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    spare = list(axes.flat)[len(present):]
    for ax in spare:
        ax.axis("off")
    handles, names_ = axes.flat[0].get_legend_handles_labels()
    if spare:  # the legend in an empty panel, where it hides no curve
        spare[0].legend(handles, names_, fontsize=8, loc="center")
    else:
        axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{len(dirs)} runs, moving average over {window} steps", fontsize=10)
    return _save(fig, Path(out))
