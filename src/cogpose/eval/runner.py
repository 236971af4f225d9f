"""The single-reference evaluation protocol: ``cogpose eval``.

For every query instance of a BOP dataset split (the targets of ``test_targets_bop19.json``) the method sees the
masked query view and ONE reference view of the same object from another image (with its GT pose), returns the
relative pose ``T_q_r`` (reference camera -> query camera, mm), and the object pose in the query camera is
``T_q_model = T_q_r @ T_r_model`` (:func:`cogpose.data.pairs.compose_query_pose`). Pairs come from a pairs file
or from :func:`cogpose.data.pairs.make_pairs` (default protocol, seed 0).

Output folder ``OUT``::

    OUT/run.json                  method, dataset, split, masks, pairs fingerprint (a resumed run must match)
    OUT/pairs.json                the pairs used (all of them, before --limit)
    OUT/journal.jsonl             one line per finished pair (estimate, errors, time; failures too), fsync'ed:
                                  the resume point - a pair found here is never estimated again
    OUT/METHOD_DATASET-test.csv   BOP19 results, appended image by image (a killed run keeps complete images),
                                  rewritten from the journal at the end of each run
    OUT/failures.jsonl            the pairs that raised, with the error (they count as misses in the scores)
    OUT/test_targets_used.json    the targets that were scored (all targets, or those of the --limit pairs)
    OUT/scores.json               AR_VSD (when every target image has depth), AR_MSSD, AR_MSPD, AR, per object,
                                  mean time per pair, n_failed, and for methods with per-point confidences the
                                  overlap IoU, ENT and Delta-Marginal
    OUT/per_object.md             the paper's per-object table (markdown)
    OUT/pairs_results.jsonl       per pair: rotation / translation error vs GT, time, GT relative rotation,
                                  overlap ratio, per-pair recalls (``ar_*``), ... (for binning, ``cogpose bench``)
    OUT/points/*.npz              (methods with confidences) per pair clouds + confidences for ``cogpose analyze``

Method contract: any object with ``name`` and ``estimate(query: RGBDView, reference: RGBDView)`` returning a
:class:`cogpose.estimator.PoseResult` (or any object with the same attributes: ``R [3, 3]``, ``t [3]`` mm,
``score``, and optionally ``conf_query [N]``, ``conf_reference [M]``, ``points_query [N, 3]``,
``points_reference [M, 3]``, ``timings``, ``extra``). ``extra`` keys ``ent``, ``delta_marginal``, ``mean_conf``
(floats, or one value per stage: the last is used) and ``semantic_query`` / ``semantic_reference`` (per-point
features ``[N, d]``, saved for the confidence analysis) are picked up when present.

Errors: a pair whose estimation raises is recorded in ``failures.jsonl`` and counted; the run goes on. A
:class:`~cogpose.errors.DependencyError` (or any ImportError) or :class:`~cogpose.errors.CheckpointError` aborts
the run (it would fail every pair; ``cogpose bench`` reports the method as skipped).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cogpose.errors import CheckpointError, DependencyError, InputError
from cogpose.io import (atomic_write_bytes, atomic_write_json, atomic_write_jsonl, atomic_write_text, open_append,
                        to_jsonable)

__all__ = [
    "JOURNAL",
    "FAILURES",
    "PAIRS_RESULTS",
    "SCORES",
    "PER_OBJECT",
    "EvalRun",
    "build_method",
    "evaluate",
    "read_journal",
    "read_jsonl",
    "select_pairs",
    "per_object_table",
    "pair_key",
    "is_symmetric",
]

JOURNAL = "journal.jsonl"
FAILURES = "failures.jsonl"
PAIRS_RESULTS = "pairs_results.jsonl"
SCORES = "scores.json"
PER_OBJECT = "per_object.md"
RUN_INFO = "run.json"
PAIRS_USED = "pairs.json"
TARGETS_USED = "test_targets_used.json"

#: extra keys (first found wins) for the OT diagnostics of the paper's Tab. 5.
_EXTRA_KEYS = {
    "ent": ("ent", "ENT"),
    "delta_marginal": ("delta_marginal", "Delta_marginal", "delta_marg"),
    "mean_conf": ("mean_conf",),
}
_SEM_KEYS = {"query": ("semantic_query", "sem_query", "feats_query"),
             "reference": ("semantic_reference", "sem_reference", "feats_reference")}


# ---------------------------------------------------------------------------------------------- helpers
def pair_key(query: Any) -> str:
    """Journal key of a query instance: ``"scene/im/gt"`` (``"scene/im/obj<id>"`` for a query without GT)."""
    if query.gt_id is None:
        return f"{query.scene_id}/{query.im_id}/obj{query.obj_id}"
    return f"{query.scene_id}/{query.im_id}/{query.gt_id}"


def read_jsonl(path: str | Path) -> list[dict]:
    """Read a JSON-lines file; a torn (unparsable) LAST line - a kill mid-write - is ignored."""
    path = Path(path)
    if not path.is_file():
        return []
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if n == len(lines) - 1:
                break
            raise InputError(f"{path}:{n + 1}: corrupt line ({exc})") from exc
    return out


#: what writes the records files that :func:`read_records` reads (named in its error)
RECORDS_HINT = "bench_wide.py writes OUT/records/<method>.jsonl"


def read_records(paths: str | Path | list[str | Path], hint: str = RECORDS_HINT) -> list[dict]:
    """The records of one or more JSON-lines files, in order (:func:`read_jsonl` each: a torn last line of a
    killed run is left out). A missing file is an :class:`InputError` that names it (``hint``: what writes them)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    missing = [str(p) for p in paths if not Path(p).is_file()]
    if missing:
        raise InputError(f"{', '.join(missing)}: no such records file ({hint})")
    return [r for p in paths for r in read_jsonl(p)]


def read_journal(out_dir: str | Path) -> dict[str, dict]:
    """``{pair key: record}`` of the pairs finished in ``out_dir`` (last record wins)."""
    return {r["key"]: r for r in read_jsonl(Path(out_dir) / JOURNAL) if "key" in r}


def _append_jsonl(f, record: dict) -> None:
    f.write(json.dumps(to_jsonable(record)) + "\n")
    f.flush()
    os.fsync(f.fileno())


def _scalar(v: Any) -> float | None:
    """A float from a float, an array / tensor (its mean: e.g. a batch of one) or a per-stage list (the last
    stage); ``None`` when not numeric or not finite."""
    if v is None:
        return None
    if isinstance(v, dict):
        return None
    if isinstance(v, (list, tuple)):  # one value per stage (coarse, fine...): the final one
        if not v:
            return None
        return _scalar(v[-1])
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.size == 0 or not np.all(np.isfinite(a)):
        return None
    return float(a.mean())


def _extra_value(extra: dict, name: str) -> float | None:
    for k in _EXTRA_KEYS[name]:
        if k in extra:
            return _scalar(extra[k])
    return None


def _array(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    return np.asarray(v)


def build_method(name: str, checkpoint: str | Path | None = None, options: dict | None = None) -> Any:
    """Instantiate a registered method (:func:`cogpose.methods.get_method`); ``checkpoint`` is passed to COG as
    ``path`` (other methods take none)."""
    from cogpose.methods import get_method

    opts = dict(options or {})
    if checkpoint is not None:
        if not name.startswith("cog"):
            raise InputError(f"checkpoint: method {name!r} takes no checkpoint (only cog does)")
        opts["path"] = str(checkpoint)
    return get_method(name, **opts)


def select_pairs(pairs: Sequence[Any], limit: int | None) -> list[Any]:
    """Pairs sorted by query (scene, image, object, gt); with ``limit`` the first ``limit`` pairs, extended so that
    no target (scene, image, object) is split (its instances are scored together)."""
    ps = sorted(pairs, key=lambda p: (p.query.scene_id, p.query.im_id, p.query.obj_id or -1,
                                      -1 if p.query.gt_id is None else p.query.gt_id))  # fmt: skip
    if limit is None:
        return ps
    if limit < 1:
        raise InputError(f"limit: must be >= 1, got {limit}")
    out: list[Any] = []
    for p in ps:
        tkey = (p.query.scene_id, p.query.im_id, p.query.obj_id)
        if len(out) >= limit and tkey != (out[-1].query.scene_id, out[-1].query.im_id, out[-1].query.obj_id):
            break
        out.append(p)
    return out


def _fingerprint(pairs: Sequence[Any]) -> str:
    h = hashlib.sha1()
    for p in sorted(pairs, key=lambda p: pair_key(p.query)):
        r = p.reference
        h.update(f"{pair_key(p.query)}>{r.scene_id}/{r.im_id}/{r.gt_id};".encode())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------------------- the run
@dataclass
class EvalRun:
    """Outcome of :func:`evaluate`: output folder, files, and the scores dict (also in ``scores.json``)."""

    out_dir: Path
    csv_path: Path
    scores: dict
    n_pairs: int
    n_estimated_now: int
    records: list[dict] = field(default_factory=list)


class _Context:
    """Per-run caches: dataset, detections, symmetries."""

    def __init__(self, ds: Any, detections: Any, masks: str = "gt") -> None:
        self.ds = ds
        self.detections = detections
        self.masks = masks
        self._syms: dict[int, np.ndarray] = {}
        self.det_used: dict[tuple[int, int, int], set[int]] = defaultdict(set)

    def sym_rotations(self, obj_id: int) -> np.ndarray:
        """``[S, 3, 3]`` symmetry rotations of the object (identity first)."""
        if obj_id not in self._syms:
            try:
                syms = self.ds.symmetries(obj_id)
                self._syms[obj_id] = np.stack([np.asarray(s["R"], dtype=np.float64) for s in syms])
            except (KeyError, InputError):
                self._syms[obj_id] = np.eye(3)[None]
        return self._syms[obj_id]

    def diameter(self, obj_id: int) -> float | None:
        info = self.ds.models_info.get(int(obj_id), {})
        return float(info["diameter"]) if "diameter" in info else None

    def query_view(self, q: Any) -> tuple[Any, dict]:
        """The query view with the GT visible mask or the assigned detection's mask; ``(view, detection info)``."""
        ds = self.ds
        if self.detections is None:
            if q.gt_id is None:
                raise InputError(f"query {pair_key(q)}: has no GT instance, so it needs --masks FILE (detections)")
            return ds.view(q.scene_id, q.im_id, q.gt_id, mask="visib"), {}
        obj = q.obj_id
        if obj is None:
            obj = int(ds.gt(q.scene_id, q.im_id)[q.gt_id]["obj_id"])
        used = self.det_used[(q.scene_id, q.im_id, int(obj))]
        gt_mask = ds.load_mask(q.scene_id, q.im_id, q.gt_id, visib=True) if q.gt_id is not None else None
        det = self.detections.match(q.scene_id, q.im_id, int(obj), gt_mask=gt_mask, exclude=used)
        if det is None or (gt_mask is not None and not _mask_overlaps(det, gt_mask)):
            raise InputError(f"query {pair_key(q)}: no detection of object {obj} overlaps the instance in {self.detections.source}")
        used.add(det.index)
        shape = ds.load_depth(q.scene_id, q.im_id).shape
        m = det.mask(tuple(shape))
        info = {"detection_index": det.index, "detection_score": det.score, "detection_time": det.time}
        if q.gt_id is not None:
            return ds.view(q.scene_id, q.im_id, q.gt_id, mask=m), info
        from cogpose.data.views import RGBDView

        K, _ = ds.camera(q.scene_id, q.im_id)
        v = RGBDView(rgb=ds.load_rgb(q.scene_id, q.im_id), depth=ds.load_depth(q.scene_id, q.im_id), K=K, mask=m,
                     pose=None, obj_id=int(obj), scene_id=q.scene_id, im_id=q.im_id, gt_id=None,
                     name=f"{q.scene_id:06d}/{q.im_id:06d}/det{det.index}")  # fmt: skip
        return v.validate(), info


def _mask_overlaps(det: Any, gt_mask: np.ndarray) -> bool:
    return bool(np.any(det.mask(tuple(gt_mask.shape)) & gt_mask))


def _pair_views(ctx: _Context, pair: Any) -> tuple[Any, Any, dict]:
    """One pair's query view (GT, detected or given mask), reference view and detection details."""
    q, r = pair.query, pair.reference
    rv = ctx.ds.view(r.scene_id, r.im_id, r.gt_id, mask="visib")
    if ctx.masks == "detect":  # the query mask found from the reference alone
        from cogpose.detect.evaluation import detect_query_view

        qv, det_info = detect_query_view(ctx, q, rv)
    else:
        qv, det_info = ctx.query_view(q)
    return qv, rv, det_info


def _estimate_pair(ctx: _Context, method: Any, pair: Any, predicts_conf: bool, points_dir: Path | None) -> dict:
    """Run the method on one pair -> the journal record (raises on failure)."""
    qv, rv, det_info = _pair_views(ctx, pair)
    t0 = time.perf_counter()
    res = method.estimate(qv, rv)
    return _pair_record(ctx, pair, qv, rv, det_info, res, time.perf_counter() - t0, predicts_conf, points_dir)


def _pair_record(ctx: _Context, pair: Any, qv: Any, rv: Any, det_info: dict, res: Any, dt: float,
                 predicts_conf: bool, points_dir: Path | None) -> dict:
    """The journal record of one pair's result ``res`` (``dt``: its seconds)."""
    from cogpose.data.pairs import compose_query_pose, relative_pose
    from cogpose.geometry.transforms import rotation_error_deg

    q, r = pair.query, pair.reference
    R = np.asarray(res.R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(res.t, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise RuntimeError("method returned a non-finite pose")
    T_est = np.eye(4)
    T_est[:3, :3], T_est[:3, 3] = R, t
    T_q_model = compose_query_pose(T_est, rv.pose)
    score = float(getattr(res, "score", 1.0))
    obj_id = int(rv.obj_id)
    rec: dict[str, Any] = {
        "key": pair_key(q), "status": "ok", "query": q.to_json(), "reference": r.to_json(), "obj_id": obj_id,
        "score": score if math.isfinite(score) else 0.0, "time": dt,
        "T_q_r": T_est, "R": T_q_model[:3, :3], "t": T_q_model[:3, 3],
        "gt_rotation_deg": pair.rotation_deg, "viewpoint_deg": pair.viewpoint_deg,
        "overlap": pair.overlap, "overlap_reference": pair.overlap_reference, "fallback": bool(pair.fallback),
        "timings": {k: float(v) for k, v in (getattr(res, "timings", None) or {}).items() if _scalar(v) is not None},
        "ambiguous": bool(getattr(res, "ambiguous", False)),
        "ambiguity_reason": (getattr(res, "ambiguity", None) or {}).get("reason"),
        **det_info,
    }  # fmt: skip
    extra = getattr(res, "extra", None) or {}
    for name in _EXTRA_KEYS:
        rec[name] = _extra_value(extra, name)
    if qv.pose is not None:
        T_gt = relative_pose(qv.pose, rv.pose)
        rec["rot_err_deg"] = float(rotation_error_deg(R, T_gt[:3, :3]))
        rec["trans_err_mm"] = float(np.linalg.norm(t - T_gt[:3, 3]))
        # symmetry-aware rotation error of the object pose: min over the model's symmetries S of
        # angle(R_est_q_model, R_gt_q_model S) (BOP models_info symmetries, as MSSD uses them)
        R_sym = qv.pose[:3, :3] @ ctx.sym_rotations(obj_id)
        errs = rotation_error_deg(np.broadcast_to(T_q_model[:3, :3], R_sym.shape).copy(), R_sym)
        rec["rot_err_sym_deg"] = float(np.min(errs))
        alts = getattr(res, "alternatives", None) or []
        if alts:  # each alternative's symmetry-aware error (the first is the returned pose): is the truth among them?
            rec["alt_rot_err_sym_deg"] = [float(np.min(rotation_error_deg(np.broadcast_to(
                compose_query_pose(np.asarray(a["T"], dtype=np.float64), rv.pose)[:3, :3], R_sym.shape).copy(), R_sym)))
                for a in alts]  # fmt: skip
        pq, pr = _array(getattr(res, "points_query", None)), _array(getattr(res, "points_reference", None))
        cq, cr = _array(getattr(res, "conf_query", None)), _array(getattr(res, "conf_reference", None))
        diam = ctx.diameter(obj_id)
        if predicts_conf and diam is not None and all(x is not None and len(x) for x in (pq, pr, cq, cr)):
            from cogpose.eval.overlap import overlap_iou, overlap_threshold_mm

            thr = overlap_threshold_mm(diam)
            ov = overlap_iou(cq, cr, pq, pr, T_gt, thr)
            rec.update(overlap_iou=ov.iou, pred_overlap_fraction=ov.n_pred / max(1, len(cq) + len(cr)),
                       gt_overlap_fraction_points=ov.n_gt / max(1, len(cq) + len(cr)))  # fmt: skip
            if points_dir is not None:
                arrays = {"points_query": pq.astype(np.float32), "points_reference": pr.astype(np.float32),
                          "conf_query": cq.astype(np.float32), "conf_reference": cr.astype(np.float32),
                          "T_q_r_gt": T_gt, "threshold_mm": np.float64(thr), "obj_id": np.int64(obj_id)}  # fmt: skip
                for side, keys in _SEM_KEYS.items():
                    for k in keys:
                        if k in extra and extra[k] is not None:
                            arrays[f"semantic_{side}"] = _array(extra[k]).astype(np.float32)
                            break
                points_dir.mkdir(parents=True, exist_ok=True)
                fn = points_dir / (pair_key(q).replace("/", "_") + ".npz")
                buf = io.BytesIO()
                np.savez_compressed(buf, **arrays)
                atomic_write_bytes(buf.getvalue(), fn)
                rec["points_file"] = str(fn.relative_to(points_dir.parent))
    return rec


def _load_pairs(ds: Any, pairs: Any, out_dir: Path, progress: bool) -> Any:
    from cogpose.data.pairs import PairSet, make_pairs, read_pairs

    if isinstance(pairs, PairSet):
        ps = pairs
    elif pairs is not None:
        ps = read_pairs(pairs)
    elif (out_dir / PAIRS_USED).is_file():
        ps = read_pairs(out_dir / PAIRS_USED)  # resume: the same pairs as the first run
    else:
        ps = make_pairs(ds, progress=progress)
    _annotate_user_pairs(ds, ps)
    return ps


def _annotate_user_pairs(ds: Any, ps: Any) -> None:
    """Fill obj_id / GT relative pose / rotation of pairs read from a minimal user file."""
    from cogpose.data.bop import InstanceRef
    from cogpose.data.pairs import relative_pose
    from cogpose.geometry.transforms import rotation_error_deg

    for p in ps.pairs:
        r = p.reference
        if r.obj_id is None:
            p.reference = r = InstanceRef(r.scene_id, r.im_id, r.gt_id, int(ds.gt(r.scene_id, r.im_id)[r.gt_id]["obj_id"]),
                                          r.visib_fract)  # fmt: skip
        q = p.query
        if q.obj_id is None and q.gt_id is not None:
            p.query = q = InstanceRef(q.scene_id, q.im_id, q.gt_id, int(ds.gt(q.scene_id, q.im_id)[q.gt_id]["obj_id"]),
                                      q.visib_fract)  # fmt: skip
        if q.obj_id is not None and q.obj_id != r.obj_id:
            raise InputError(f"pairs: query {pair_key(q)} shows object {q.obj_id} but its reference shows {r.obj_id}")
        if q.gt_id is not None and (p.T_q_r is None or p.rotation_deg is None):
            Tq, Tr = ds.pose(q.scene_id, q.im_id, q.gt_id), ds.pose(r.scene_id, r.im_id, r.gt_id)
            p.T_q_r = relative_pose(Tq, Tr)
            p.rotation_deg = float(rotation_error_deg(Tq[:3, :3], Tr[:3, :3]))


def _check_run_info(out_dir: Path, info: dict, restart: bool) -> None:
    path = out_dir / RUN_INFO
    if path.is_file() and not restart:
        old = json.loads(path.read_text(encoding="utf-8"))
        for k in ("method", "dataset", "split", "masks", "pairs_fingerprint", "method_options"):
            if old.get(k) != info.get(k):
                raise InputError(
                    f"out {out_dir}: holds a run with {k} = {old.get(k)!r}, this run has {info.get(k)!r}; "
                    "use another --out (or --restart to discard it)"
                )
    atomic_write_json(info, path, trailing_newline=True)


def _image_rows(pairs_of_image: Sequence[Any], journal: dict, det_times: dict):
    from cogpose.eval.results_io import Estimate

    ests, total = [], 0.0
    for p in pairs_of_image:
        rec = journal[pair_key(p.query)]
        total += float(rec.get("time", 0.0))
        if rec.get("status") == "ok":
            ests.append(Estimate(p.query.scene_id, p.query.im_id, rec["obj_id"], rec["score"], rec["R"], rec["t"]))
    key = (pairs_of_image[0].query.scene_id, pairs_of_image[0].query.im_id)
    if det_times.get(key, -1.0) > 0:
        total += det_times[key]
    return ests, total


def evaluate(
    dataset: str | Path,
    method: str | Any,
    out: str | Path,
    pairs: str | Path | Any | None = None,
    masks: str | Path = "gt",
    checkpoint: str | Path | None = None,
    limit: int | None = None,
    method_options: dict | None = None,
    split: str | None = None,
    metrics: Sequence[str] | None = None,
    save_points: bool | None = None,
    progress: bool = True,
    restart: bool = False,
    method_name: str | None = None,
    on_record: Callable[[dict], None] | None = None,
    batch_size: int = 1,
) -> EvalRun:
    """Run a method on every pair of a BOP dataset split, write the results and score them (module docstring).

    Args:
        dataset: BOP dataset root (or split folder).
        method: registered method name (:data:`cogpose.methods.REGISTRY`) or a method object.
        out: output folder; an existing run there is resumed (same method / dataset / masks / pairs).
        pairs: pairs JSON (or a :class:`~cogpose.data.pairs.PairSet`); default: the folder's ``pairs.json``
            from an earlier run, else :func:`~cogpose.data.pairs.make_pairs` (default protocol).
        masks: ``"gt"`` (visible GT masks), ``"detect"`` (:func:`cogpose.detect.evaluation.detect_query_view`:
            the query image searched for the pair's reference object) or a detections JSON (CNOS / UnoSeg
            format, :mod:`cogpose.data.detections`);
            the detection assigned to a query instance is its best mask-IoU match among the unassigned
            detections of that object in the image, and the image's detection time is added to its time.
        checkpoint: COG checkpoint (``--checkpoint``).
        limit: only the first ``limit`` pairs (whole targets); scoring then uses their targets only.
        method_options: keyword options for the method factory (e.g. ``{"refine_iters": 2}`` for COG).
        metrics: default ``mssd, mspd`` plus ``vsd`` when every scored target image has depth.
        save_points: save per-pair clouds + confidences (default: when the method predicts confidences).
        restart: discard the journal / CSV of an earlier run in ``out``.
        on_record: called with each new journal record (tests, progress hooks).
        batch_size: pairs per call of the method's ``estimate_batch`` (COG: one network pass and the post-processing
            in threads, :class:`~cogpose.inference.post.PostConfig` ``workers``); the journal is still written
            pair by pair. 1: ``estimate`` pair by pair.
    """
    if int(batch_size) < 1:
        raise InputError(f"batch_size: must be >= 1, got {batch_size}")
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import write_pairs
    from cogpose.eval.results_io import bop_dataset_name, result_filename
    from cogpose.io import FolderLock

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with FolderLock(out_dir, "cogpose eval"):  # one run per folder: a second refuses instead of mixing journals
        ds = BopDataset(dataset, split=split)
        name = method_name or (method if isinstance(method, str) else str(getattr(method, "name", type(method).__name__)))
        method_obj = None if isinstance(method, str) else method
        masks_s = str(masks)
        detections = None
        if masks_s not in ("gt", "detect"):
            from cogpose.data.detections import load_detections

            detections = load_detections(masks_s)
        if restart:
            for fn in (JOURNAL, FAILURES, PAIRS_RESULTS, SCORES, PER_OBJECT, PAIRS_USED):
                (out_dir / fn).unlink(missing_ok=True)
        ps = _load_pairs(ds, pairs, out_dir, progress)
        info = {"format": "cogpose-eval-run", "version": 1, "method": name, "dataset": str(Path(ds.root).resolve()),
                "split": ds.split, "masks": masks_s if detections is None else str(Path(masks_s).resolve()),
                "pairs_fingerprint": _fingerprint(ps.pairs), "method_options": dict(method_options or {}),
                "checkpoint": None if checkpoint is None else str(checkpoint)}  # fmt: skip
        _check_run_info(out_dir, info, restart)  # before pairs.json is (re)written: a refused run changes nothing
        write_pairs(out_dir / PAIRS_USED, ps)
        selected = select_pairs(ps.pairs, limit)
        csv_path = out_dir / result_filename(name, bop_dataset_name(ds.root), ds.split.split("_")[0])
        if restart:
            csv_path.unlink(missing_ok=True)

        run = _PairRun(out_dir, read_journal(out_dir), selected, detections, on_record, progress, batch_size)
        pending = [p for p in selected if pair_key(p.query) not in run.journal]
        if pending and method_obj is None:  # before any file is written: a method that cannot be built leaves no CSV
            method_obj = build_method(name if method_name is None else method, checkpoint, method_options)
        run.estimate(csv_path, _Context(ds, detections, masks_s), method_obj, name, pending, save_points)
        records, scores = _write_run_results(run, ds, ps, csv_path, name, masks_s, metrics, limit is not None, progress)
        return EvalRun(out_dir, csv_path, scores, len(selected), run.n_new, records)


class _PairRun:
    """The pairs of one :func:`evaluate` call: the journal of finished pairs, the pairs by query image, the
    detection times, and the estimation of the pending pairs (journal + results CSV written pair by pair)."""

    def __init__(self, out_dir: Path, journal: dict, selected: Sequence[Any], detections: Any,
                 on_record: Callable[[dict], None] | None, progress: bool, batch_size: int = 1):
        self.out_dir, self.journal, self.selected = out_dir, journal, selected
        self.batch_size = int(batch_size)
        self.on_record, self.progress, self.n_new = on_record, progress, 0
        self.by_image: dict[tuple[int, int], list[Any]] = defaultdict(list)
        for p in selected:
            self.by_image[(p.query.scene_id, p.query.im_id)].append(p)
        self.det_times: dict[tuple[int, int], float] = {}
        if detections is not None:
            self.det_times = {k: detections.image_time(*k) for k in self.by_image}

    def image_rows(self, plist: Sequence[Any]):
        return _image_rows(plist, self.journal, self.det_times)

    def _write_image_if_done(self, writer: Any, key: tuple[int, int]) -> None:
        plist = self.by_image[key]
        if key not in writer.done_images and all(pair_key(pp.query) in self.journal for pp in plist):
            ests, tt = self.image_rows(plist)
            writer.write_image(key[0], key[1], ests, tt)

    def estimate(self, csv_path: Path, ctx: Any, method_obj: Any, name: str, pending: Sequence[Any],
                 save_points: bool | None) -> None:
        """Estimate the ``pending`` pairs, appending each record to the journal and each finished image to the CSV."""
        from cogpose.eval.results_io import ResultsWriter

        writer = ResultsWriter(csv_path, resume=True)
        try:
            # images finished in the journal but not yet in the CSV (killed between the two writes)
            for key in self.by_image:
                self._write_image_if_done(writer, key)
            if not pending:
                return
            predicts_conf = bool(getattr(method_obj, "predicts_confidence", name.startswith("cog")))
            points_dir = self.out_dir / "points" if (predicts_conf if save_points is None else save_points) else None
            bar = None
            if self.progress:
                from tqdm import tqdm

                bar = tqdm(total=len(self.selected), initial=len(self.selected) - len(pending), desc=f"eval {name}",
                           unit="pair")  # fmt: skip
            with open_append(self.out_dir / JOURNAL) as jf:
                for s in range(0, len(pending), self.batch_size):
                    chunk = pending[s : s + self.batch_size]
                    for p, rec in zip(chunk, self._estimate_chunk(ctx, method_obj, chunk, predicts_conf, points_dir)):
                        _append_jsonl(jf, rec)
                        self.journal[rec["key"]] = json.loads(json.dumps(to_jsonable(rec)))
                        self.n_new += 1
                        if self.on_record is not None:
                            self.on_record(rec)
                        if bar is not None:
                            bar.update(1)
                            if rec["status"] == "failed":
                                bar.set_postfix(failed=sum(1 for pp in self.selected
                                                           if self.journal.get(pair_key(pp.query), {}).get("status") == "failed"))  # fmt: skip
                        self._write_image_if_done(writer, (p.query.scene_id, p.query.im_id))
            if bar is not None:
                bar.close()
        finally:
            writer.close()

    def _estimate_chunk(self, ctx: Any, method_obj: Any, chunk: Sequence[Any], predicts_conf: bool,
                        points_dir: Path | None) -> list[dict]:
        """The records of ``chunk``'s pairs: one ``estimate_batch`` call when the method has one (the time of each
        pair is the batch's share), else pair by pair. A batch that fails is run again pair by pair, so that only
        the pair that fails is recorded as failed."""
        if len(chunk) == 1 or not hasattr(method_obj, "estimate_batch"):
            return [self._estimate_one(ctx, method_obj, p, predicts_conf, points_dir) for p in chunk]
        try:
            views = [_pair_views(ctx, p) for p in chunk]
            t0 = time.perf_counter()
            results = method_obj.estimate_batch([(qv, rv) for qv, rv, _ in views], batch_size=len(chunk))
            dt = (time.perf_counter() - t0) / len(chunk)
            return [_pair_record(ctx, p, qv, rv, det, res, dt, predicts_conf, points_dir)
                    for p, (qv, rv, det), res in zip(chunk, views, results)]  # fmt: skip
        except (DependencyError, CheckpointError, ImportError, KeyboardInterrupt):
            raise
        except Exception:  # noqa: BLE001 - one bad pair fails its batch: retried one by one below
            return [self._estimate_one(ctx, method_obj, p, predicts_conf, points_dir) for p in chunk]

    def _estimate_one(self, ctx: Any, method_obj: Any, p: Any, predicts_conf: bool, points_dir: Path | None) -> dict:
        """One pair's journal record; a failure of the pair is recorded (and logged to the failures file)."""
        key = pair_key(p.query)
        try:
            return _estimate_pair(ctx, method_obj, p, predicts_conf, points_dir)
        except (DependencyError, CheckpointError, ImportError, KeyboardInterrupt):
            raise  # would fail every pair: abort (bench reports the method as skipped)
        except Exception as exc:  # noqa: BLE001 - any failure of one pair is recorded, the run goes on
            rec = {"key": key, "status": "failed", "query": p.query.to_json(), "reference": p.reference.to_json(),
                   "obj_id": p.reference.obj_id, "time": 0.0, "error": f"{type(exc).__name__}: {exc}",
                   "traceback": traceback.format_exc(limit=4)[-2000:],
                   "gt_rotation_deg": p.rotation_deg, "overlap": p.overlap}  # fmt: skip
            with open_append(self.out_dir / FAILURES) as ff:
                _append_jsonl(ff, {k: rec[k] for k in ("key", "query", "reference", "obj_id", "error", "traceback")})
            return rec


def _write_run_results(run: _PairRun, ds: Any, ps: Any, csv_path: Path, name: str, masks_s: str, metrics: Any,
                       limited: bool, progress: bool) -> tuple[list[dict], dict]:
    """The canonical CSV of exactly this run's pairs (also fixes an image written by an earlier run with a smaller
    ``limit``), the scores, the per-pair records and the per-object table -> ``(records, scores)``."""
    from cogpose.eval.results_io import write_results

    all_ests = []
    for key, plist in sorted(run.by_image.items()):
        ests, tt = run.image_rows(plist)
        for e in ests:
            e.time = tt
        all_ests.extend(ests)
    write_results(csv_path, all_ests)
    records = [run.journal[pair_key(p.query)] for p in run.selected]
    scores, per_pair = _score(ds, ps, run.selected, records, all_ests, run.out_dir, metrics, limited, progress)
    for rec, pp in zip(records, per_pair):
        rec.update(pp)
    atomic_write_jsonl(records, run.out_dir / PAIRS_RESULTS)
    scores = {"method": name, "dataset": str(ds.root), "split": ds.split, "masks": masks_s,
              "results_csv": str(csv_path), **scores}  # fmt: skip
    atomic_write_json(scores, run.out_dir / SCORES)
    atomic_write_text(per_object_table(scores), run.out_dir / PER_OBJECT)
    return records, scores


# ------------------------------------------------------------------------------------------- scoring
def _score(ds, ps, selected, records, estimates, out_dir: Path, metrics, limited: bool, progress: bool):
    from cogpose.data import bop_io
    from cogpose.eval import metrics as M
    from cogpose.eval.scoring import BopGroundTruth, score_estimates

    # targets: the dataset's (all of them, or those of the selected pairs), else one per query (scene, im, obj)
    run_t: dict[tuple[int, int, int], int] = defaultdict(int)
    for p in selected:
        if p.query.obj_id is not None:
            run_t[(p.query.scene_id, p.query.im_id, int(p.query.obj_id))] += 1
    if ds.has_targets():
        targets = ds.targets()
        if limited:
            targets = [t for t in targets if (t["scene_id"], t["im_id"], t["obj_id"]) in run_t]
    else:
        targets = [{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": n} for (s, i, o), n in sorted(run_t.items())]
    bop_io.save_json(out_dir / TARGETS_USED, targets)
    gt = BopGroundTruth.load(ds.root, split=ds.split, targets_file=out_dir / TARGETS_USED,
                             models_dir=_models_dir(ds))  # fmt: skip
    if metrics is None:
        metrics = ["mssd", "mspd"]
        try:
            gt.check_depth()
            metrics = ["vsd", "mssd", "mspd"]
        except InputError:
            pass
    recs_out: dict = {}
    scores = score_estimates(gt, estimates, metrics, progress=progress, records_out=recs_out)

    # per-pair recalls (estimate vs its own GT instance): the bins of `cogpose bench`
    ok = [r for r in records if r.get("status") == "ok"]
    # the (scene, im, obj) group and position in it of every ok record, in the order the estimates were built
    # (images sorted, pairs in order): ErrorRecord.est_id is that position
    group_pos: dict[str, tuple[tuple[int, int, int], int]] = {}
    pos: dict[tuple[int, int, int], int] = defaultdict(int)
    sel_by_image: dict[tuple[int, int], list[Any]] = defaultdict(list)
    for p in selected:
        sel_by_image[(p.query.scene_id, p.query.im_id)].append(p)
    rec_by_key = {r["key"]: r for r in records}
    for ikey in sorted(sel_by_image):
        for p in sel_by_image[ikey]:
            r = rec_by_key[pair_key(p.query)]
            if r.get("status") != "ok":
                continue
            g = (p.query.scene_id, p.query.im_id, int(r["obj_id"]))
            group_pos[r["key"]] = (g, pos[g])
            pos[g] += 1
    thresholds = {"vsd": M.BOP19_VSD_THRESHOLDS, "mssd": M.BOP19_MSSD_THRESHOLDS, "mspd": M.BOP19_MSPD_THRESHOLDS}
    err_index: dict[str, dict] = {m: {(x.scene_id, x.im_id, x.obj_id, x.est_id): x for x in recs} for m, recs in recs_out.items()}
    per_pair = []
    for r in records:
        d: dict[str, Any] = {}
        gid = r.get("query", {}).get("gt_id")
        for m in metrics:
            if m not in thresholds:
                continue
            val = 0.0
            if r["key"] in group_pos and gid is not None:
                g, i = group_pos[r["key"]]
                er = err_index.get(m, {}).get((*g, i))
                if er is not None and gid in er.errors:
                    e = np.asarray(er.errors[gid], dtype=np.float64)
                    ths = np.asarray(thresholds[m], dtype=np.float64)
                    val = float(np.mean(e[:, None] < ths[None, :]))
            d[f"ar_{m}"] = val
        vals = [d[f"ar_{m}"] for m in ("vsd", "mssd", "mspd") if f"ar_{m}" in d]
        d["ar"] = float(np.mean(vals)) if vals else None
        per_pair.append(d)

    # run statistics
    times = [float(r["time"]) for r in ok]
    failed = [r for r in records if r.get("status") != "ok"]
    scores["n_pairs"] = len(records)
    scores["n_failed"] = len(failed)
    scores["n_skipped_queries"] = len(ps.skipped)
    scores["time_per_pair"] = float(np.mean(times)) if times else None
    scores["time_per_pair_median"] = float(np.median(times)) if times else None
    for k, src in (("rot_err_deg_median", "rot_err_deg"), ("rot_err_sym_deg_median", "rot_err_sym_deg")):
        v = [r[src] for r in ok if r.get(src) is not None]
        scores[k] = float(np.median(v)) if v else None
    for k in ("overlap_iou", "ent", "delta_marginal", "mean_conf"):
        v = [r[k] for r in ok if r.get(k) is not None]
        scores[k] = float(np.mean(v)) if v else None
    # per-object additions
    by_obj: dict[int, list[dict]] = defaultdict(list)
    for r in records:
        if r.get("obj_id") is not None:
            by_obj[int(r["obj_id"])].append(r)
    for o, rs in by_obj.items():
        row = scores["per_object"].setdefault(str(o), {"n_targets": 0})
        row["n_pairs"] = len(rs)
        row["n_failed"] = sum(1 for r in rs if r.get("status") != "ok")
        ovs = [r["overlap"] for r in rs if r.get("overlap") is not None]
        row["overlap"] = float(np.mean(ovs)) if ovs else None
        ious = [r["overlap_iou"] for r in rs if r.get("overlap_iou") is not None]
        row["overlap_iou"] = float(np.mean(ious)) if ious else None
        row["symmetric"] = is_symmetric(ds.models_info.get(o, {}))
    return scores, per_pair


def is_symmetric(model_info: dict) -> bool:
    """True when ``models_info`` declares discrete or continuous symmetries."""
    return any(len(model_info.get(k) if model_info.get(k) is not None else ()) > 0
               for k in ("symmetries_discrete", "symmetries_continuous"))  # fmt: skip


def _models_dir(ds: Any) -> str:
    """``models_eval`` when present (the BOP toolkit's choice for scoring), else the dataset's models folder."""
    return "models_eval" if (Path(ds.root) / "models_eval" / "models_info.json").is_file() else str(ds.models_dir)


def per_object_table(scores: dict, names: dict[int, str] | None = None) -> str:
    """The paper's per-object table (markdown) with pairs, failures, GT overlap and overlap IoU columns."""
    from cogpose.eval.scoring import ALL_METRICS

    metrics = [m for m in scores.get("metrics", []) if m in ALL_METRICS]
    cols = ["AR_" + m.upper() for m in metrics]

    def f(x: Any) -> str:
        return "-" if x is None else f"{100 * float(x):.1f}"

    has_iou = scores.get("overlap_iou") is not None
    head = ["object", "pairs", "failed"] + [c.replace("_", " ") for c in cols] + ["AR", "GT overlap"]
    head += ["overlap IoU"] if has_iou else []
    lines = [f"# {scores.get('method', '')} on {Path(str(scores.get('dataset', ''))).name}", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]  # fmt: skip
    for o, row in sorted(scores.get("per_object", {}).items(), key=lambda kv: int(kv[0])):
        name = (names or {}).get(int(o), str(o)) + (" (sym.)" if row.get("symmetric") else "")
        cells = [name, str(row.get("n_pairs", row.get("n_targets", 0))), str(row.get("n_failed", 0))]
        cells += [f(row.get(c)) for c in cols] + [f(row.get("AR")), f(row.get("overlap"))]
        cells += [f(row.get("overlap_iou"))] if has_iou else []
        lines.append("| " + " | ".join(cells) + " |")
    overall = scores.get("AR") if scores.get("AR") is not None else scores.get("AR_mean_of_computed")
    cells = ["**all**", str(scores.get("n_pairs", 0)), str(scores.get("n_failed", 0))]
    cells += [f(scores.get(c)) for c in cols] + [f(overall), "-"] + ([f(scores.get("overlap_iou"))] if has_iou else [])
    lines.append("| " + " | ".join(cells) + " |")
    tp = scores.get("time_per_pair")
    lines += ["", f"Mean time per pair: {tp:.3f} s." if tp is not None else "Mean time per pair: -.",
              "AR values in %; AR = mean of the computed AR_VSD / AR_MSSD / AR_MSPD."]  # fmt: skip
    if "vsd" not in metrics:
        lines.append("VSD not computed (some target images have no depth); AR is the mean of MSSD and MSPD.")
    return "\n".join(lines) + "\n"
