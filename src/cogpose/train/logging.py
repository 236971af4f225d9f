"""Training logs: a CSV file per stream (``metrics.csv`` for training steps, ``val_metrics.csv`` for validations)
and TensorBoard event files, both resumable.

CSV rows are flushed as they are written, so a killed run loses nothing it logged. On ``--resume`` from a
checkpoint at step ``s`` every row with ``step > s`` is dropped (those steps are replayed), which keeps the curve
free of duplicated or missing steps; TensorBoard gets ``purge_step = s + 1`` for the same reason.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Mapping

from cogpose.io import atomic_write_text, open_append

METRICS_CSV = "metrics.csv"
VAL_CSV = "val_metrics.csv"


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            return str(v)
        return f"{v:.6g}"
    return v


class CsvLog:
    """Append-only CSV with a growing header: a new key rewrites the file once with the wider header."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.fields: list[str] = []
        self._fh = None
        self._writer: csv.DictWriter | None = None
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as f:
                reader = csv.reader(f)
                self.fields = next(reader, [])

    def truncate_after(self, step: int) -> int:
        """Drop rows with ``step > step`` (and any torn last line); returns the number of rows kept."""
        if not self.path.is_file():
            return 0
        rows = read_csv(self.path)
        kept = [r for r in rows if _as_int(r.get("step")) is not None and _as_int(r["step"]) <= step]
        self._rewrite(self.fields, kept)
        return len(kept)

    def _rewrite(self, fields: list[str], rows: list[Mapping[str, Any]]) -> None:
        self.close()
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        atomic_write_text(buf.getvalue(), self.path)
        self.fields = list(fields)

    def write(self, row: Mapping[str, Any]) -> None:
        row = {k: _fmt(v) for k, v in row.items()}
        new = [k for k in row if k not in self.fields]
        if new or not self.path.is_file():
            fields = self.fields + new
            rows = read_csv(self.path) if self.path.is_file() else []
            self._rewrite(fields, rows)
        if self._fh is None:
            self._fh = open_append(self.path, newline="")
            self._writer = csv.DictWriter(self._fh, fieldnames=self.fields, extrasaction="ignore")
        assert self._writer is not None
        self._writer.writerow(row)
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
            self._writer = None


def _as_int(v: Any) -> int | None:
    try:
        return int(float(v))
    except (TypeError, ValueError):
        return None


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """Rows of a metrics CSV as dicts of strings; a torn (incomplete) last line is ignored."""
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        text = f.read()
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines = lines[:-1]  # a kill in the middle of a write
    if not lines:
        return []
    reader = csv.DictReader(lines)
    n = len(reader.fieldnames or [])
    out = []
    for r in reader:
        if None in r or sum(v is not None for v in r.values()) != n:
            continue
        out.append(dict(r))
    return out


def read_metrics(path: str | Path) -> dict[str, list[float]]:
    """A metrics CSV as columns of floats (``nan`` where a row has no value), sorted by step."""
    rows = read_csv(path)
    rows.sort(key=lambda r: _as_int(r.get("step")) or 0)
    cols: dict[str, list[float]] = {}
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    for k in keys:
        vals = []
        for r in rows:
            try:
                vals.append(float(r.get(k, "") or "nan"))
            except ValueError:
                vals.append(float("nan"))
        cols[k] = vals
    return cols


class RunLogger:
    """CSV + TensorBoard logging for the main rank of a run (other ranks get a disabled logger)."""

    def __init__(self, run_dir: str | Path, enabled: bool = True, tensorboard: bool = True, resume_step: int | None = None):
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self.train = CsvLog(self.run_dir / METRICS_CSV) if enabled else None
        self.val = CsvLog(self.run_dir / VAL_CSV) if enabled else None
        if enabled and resume_step is not None:
            self.train.truncate_after(resume_step)
            self.val.truncate_after(resume_step)
        elif enabled and resume_step is None:
            # a fresh run in a reused folder starts new files
            for log in (self.train, self.val):
                if log.path.is_file():
                    log.path.unlink()
                log.fields = []
        self.tb = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # pragma: no cover - tensorboard is in the train extra
                SummaryWriter = None
            if SummaryWriter is not None:
                kwargs = {"purge_step": resume_step + 1} if resume_step is not None else {}
                self.tb = SummaryWriter(log_dir=str(self.run_dir / "tb"), **kwargs)

    def log_train(self, step: int, values: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        self.train.write({"step": step, **values})
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and k != "epoch" and math.isfinite(float(v)):
                    self.tb.add_scalar(f"train/{k}", float(v), step)

    def log_val(self, step: int, values: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        self.val.write({"step": step, **values})
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(float(v)):
                    self.tb.add_scalar(f"val/{k}", float(v), step)
            self.tb.flush()

    def flush(self) -> None:
        if self.tb is not None:
            self.tb.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        self.train.close()
        self.val.close()
        if self.tb is not None:
            self.tb.close()
            self.tb = None
