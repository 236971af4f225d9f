"""Pose results in the BOP19 CSV format, read/write, incremental and resumable.

Format (bop_toolkit ``inout.save_bop_results`` / ``load_bop_results``, accepted unchanged by the BOP server)::

    scene_id,im_id,obj_id,score,R,t,time
    2,3,1,0.93,r11 r12 r13 r21 r22 r23 r31 r32 r33,t1 t2 t3,0.154

``R`` row-major model -> camera rotation, ``t`` translation in mm, ``time`` the wall-clock seconds spent on the
whole image (the same value on every row of an image; -1 when unknown). The file is named
``METHOD_DATASET-SPLIT.csv`` (:func:`result_filename`); METHOD must not contain ``_``.

:class:`ResultsWriter` appends one image at a time and flushes it to disk, so a killed run loses at most the image
in progress; reopening the file resumes (a torn last line is cut off) and :attr:`ResultsWriter.done_images` says
what is finished.
"""

from __future__ import annotations

import os
import re as _re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cogpose.errors import InputError
from cogpose.io import atomic_write_text, cut_torn_tail

__all__ = [
    "to_bop_estimates",
    "HEADER",
    "Estimate",
    "read_results",
    "write_results",
    "ResultsWriter",
    "result_filename",
    "parse_result_filename",
    "bop_dataset_name",
    "times_per_image",
]

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class Estimate:
    """One pose estimate: object ``obj_id`` in image ``(scene_id, im_id)``; ``R`` float64[3, 3], ``t`` float64[3]
    mm (model -> camera), ``score`` (higher = more confident), ``time`` seconds for the image (-1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.scene_id, self.im_id, self.obj_id = int(self.scene_id), int(self.im_id), int(self.obj_id)
        self.score, self.time = float(self.score), float(self.time)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    def to_row(self, time: float | None = None) -> str:
        """The CSV line (no newline). ``repr`` of the floats keeps full precision."""
        r = " ".join(repr(float(x)) for x in self.R.reshape(-1))
        tt = " ".join(repr(float(x)) for x in self.t)
        tm = self.time if time is None else float(time)
        return f"{self.scene_id},{self.im_id},{self.obj_id},{self.score!r},{r},{tt},{tm!r}"


def _parse_row(line: str, where: str) -> Estimate:
    elems = line.split(",")
    if len(elems) != 7:
        raise InputError(f"{where}: expected 7 comma-separated fields ({HEADER}), got {len(elems)}")
    try:
        R = np.array([float(x) for x in elems[4].split()], dtype=np.float64)
        t = np.array([float(x) for x in elems[5].split()], dtype=np.float64)
        est = Estimate(
            scene_id=int(elems[0]),
            im_id=int(elems[1]),
            obj_id=int(elems[2]),
            score=float(elems[3]),
            R=R.reshape(3, 3) if R.size == 9 else R,
            t=t.reshape(3) if t.size == 3 else t,
            time=float(elems[6]),
        )
    except ValueError as exc:
        raise InputError(f"{where}: malformed row ({exc})") from exc
    if not (np.all(np.isfinite(est.R)) and np.all(np.isfinite(est.t)) and np.isfinite(est.score)):
        raise InputError(f"{where}: non-finite R, t or score")
    return est


def read_results(path: str | Path) -> list[Estimate]:
    """Read a BOP19 results CSV -> list of :class:`Estimate` (file order). The header line is optional."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: results file not found")
    out: list[Estimate] = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            line = line.strip()
            if not line or (n == 1 and line.replace(" ", "") == HEADER):
                continue
            out.append(_parse_row(line, f"{path}:{n}"))
    return out


def times_per_image(estimates: Iterable[Estimate], tol: float = 1e-3) -> dict[tuple[int, int], float]:
    """``{(scene_id, im_id): time}``; raises InputError when an image has different times (BOP requires one)."""
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > tol:
            raise InputError(
                f"results: scene {e.scene_id} image {e.im_id} has different times ({times[key]} vs {e.time}); "
                "BOP needs one time per image"
            )
        times.setdefault(key, e.time)
    return times


def write_results(path: str | Path, estimates: Iterable[Estimate]) -> Path:
    """Write a complete results CSV (atomically, :func:`cogpose.io.atomic_write_text`)."""
    path = Path(path)
    atomic_write_text("".join([HEADER + "\n"] + [e.to_row() + "\n" for e in estimates]), path)
    return path


class ResultsWriter:
    """Append-only writer of a results CSV, one image at a time, resumable.

    >>> with ResultsWriter("out/cog_ycbv-test.csv") as w:   # doctest: +SKIP
    ...     if (48, 1) not in w.done_images:
    ...         w.write_image(48, 1, [est_a, est_b], time=0.31)

    Args:
        path: the CSV file.
        resume: keep an existing file (its complete rows count as done); ``False`` starts it afresh.
    """

    def __init__(self, path: str | Path, resume: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.done_images: set[tuple[int, int]] = set()
        self.estimates: list[Estimate] = []
        if resume and self.path.is_file() and self.path.stat().st_size > 0:
            self._repair()
            self.estimates = read_results(self.path)
            self.done_images = {(e.scene_id, e.im_id) for e in self.estimates}
        else:
            with open(self.path, "w", encoding="utf-8") as f:
                f.write(HEADER + "\n")
        self._f = open(self.path, "a", encoding="utf-8")

    def _repair(self) -> None:
        """Cut a torn last line (a kill mid-write) so the file ends with a complete row."""
        cut_torn_tail(self.path)
        if self.path.stat().st_size == 0:  # not even the header survived
            with open(self.path, "w", encoding="utf-8") as f:
                f.write(HEADER + "\n")

    def write_image(self, scene_id: int, im_id: int, estimates: Iterable[Estimate], time: float) -> None:
        """Append every estimate of one image with the image's total ``time`` (s) and flush to disk."""
        ests = list(estimates)
        for e in ests:
            if (e.scene_id, e.im_id) != (int(scene_id), int(im_id)):
                raise InputError(f"results: estimate for ({e.scene_id}, {e.im_id}) passed with image ({scene_id}, {im_id})")
        if ests:
            self._f.write("".join(e.to_row(time) + "\n" for e in ests))
            self._f.flush()
            os.fsync(self._f.fileno())
        for e in ests:
            e.time = float(time)
        self.estimates.extend(ests)
        self.done_images.add((int(scene_id), int(im_id)))

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_NAME_OK = _re.compile(r"[^A-Za-z0-9\-]+")


def result_filename(method: str, dataset: str, split: str = "test") -> str:
    """``METHOD_DATASET-SPLIT.csv``; characters other than letters, digits and ``-`` in METHOD become ``-``
    (the toolkit splits the name at ``_``), e.g. ``fpfh_ransac`` -> ``fpfh-ransac_lmo-test.csv``."""
    m = _NAME_OK.sub("-", method).strip("-")
    d = _NAME_OK.sub("", dataset)
    s = _NAME_OK.sub("", split)
    if not m or not d or not s:
        raise InputError(f"result file name: method {method!r}, dataset {dataset!r}, split {split!r} must be non-empty")
    return f"{m}_{d}-{s}.csv"


def parse_result_filename(path: str | Path) -> tuple[str, str, str]:
    """``.../METHOD_DATASET-SPLIT[-TYPE].csv`` -> ``(method, dataset, split)`` (as the toolkit parses it)."""
    name = Path(path).stem
    parts = name.split("_")
    if len(parts) < 2 or "-" not in parts[1]:
        raise InputError(f"{path}: result file name must look like METHOD_DATASET-SPLIT.csv")
    ds = parts[1].split("-")
    return parts[0], ds[0], ds[1]


def bop_dataset_name(root: str | Path) -> str:
    """Default BOP dataset name of a dataset folder: its name up to the first ``_`` or ``-``
    (``.../ycbv_real`` -> ``ycbv``, ``.../lmo`` -> ``lmo``)."""
    name = Path(root).resolve().name
    return _re.split(r"[_\-]", name)[0] or name


def to_bop_estimates(result: Any, scene_id: int | None = None, obj_id: int | None = None) -> list:
    """BOP19 :class:`Estimate` rows of a :class:`cogpose.track.TrackResult` (object pose, score, the frame's time);
    needs the object poses (a reference with ``pose``). ``scene_id`` / ``obj_id`` fill frames that lack them (default 0 / 1)."""
    rows = []
    for f in result.frames:
        if f.T_query_model is None:
            raise InputError("BOP results need the object pose: the reference has no pose (reference_pose.json)")
        sid = f.scene_id if f.scene_id is not None else (0 if scene_id is None else scene_id)
        oid = obj_id if obj_id is not None else (f.obj_id if f.obj_id is not None else 1)
        rows.append(Estimate(scene_id=sid, im_id=f.im_id if f.im_id is not None else f.index, obj_id=oid,
                             score=f.score, R=f.T_query_model[:3, :3], t=f.T_query_model[:3, 3], time=f.time_s))
    return rows
