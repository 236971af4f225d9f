"""BOP19 scoring of pose results: errors, greedy matching, recalls, AR per metric, per object and overall.

This reproduces the BOP toolkit pipeline ``scripts/eval_bop19_pose.py`` -> ``eval_calc_errors.py`` +
``eval_calc_scores.py`` (localization task, ``n_top = -1``, ``visib_gt_min = -1``):

1. **Targets** (``test_targets_bop19.json``): one entry per (scene, image, object) with ``inst_count``. Estimates
   for anything that is not a target are ignored.
2. **Errors**: the estimates of a target are sorted by score (descending) and only the top ``inst_count`` are kept;
   each is compared with *every* GT instance of the same object in the image. MSSD is ``inf`` when the two model
   centres are at least one diameter apart (the toolkit's shortcut), then divided by the diameter; MSPD is
   multiplied by ``640 / image_width``; VSD is computed for each tau (1 when the bounding-sphere projections do not
   overlap).
3. **Valid GT**: in each target image, for each target object, the ``inst_count`` GT instances with the largest
   ``visib_fract`` (ties: GT order) are valid; all other GT instances are not (so instances below 10 %
   visibility, which the target file does not count, never need to be found).
4. **Matching**, separately for every threshold (and every tau for VSD): per (image, object), estimates in
   decreasing score order are matched greedily to the valid, not yet matched GT instance with the lowest error
   that is below the threshold (strictly).
5. **Recall** = matched valid GT / all valid GT (the sum of ``inst_count``); AR_MSSD, AR_MSPD average the recall
   over 10 thresholds (0.05..0.5 x diameter; 5..50 px), AR_VSD over 10 x 10 (tau, threshold) pairs, and
   AR = mean(AR_VSD, AR_MSSD, AR_MSPD). Per-object ARs use the same counts restricted to one object.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from cogpose.data import bop_io
from cogpose.errors import InputError
from cogpose.eval import metrics as M
from cogpose.eval.results_io import Estimate, read_results, times_per_image

__all__ = [
    "ALL_METRICS",
    "BopGroundTruth",
    "ErrorRecord",
    "compute_errors",
    "valid_gt_masks",
    "match_poses",
    "recalls_for_threshold",
    "score_estimates",
    "score_results_file",
    "per_object_markdown",
]

ALL_METRICS = ("vsd", "mssd", "mspd")


# ------------------------------------------------------------------------------------------ dataset


@dataclass
class BopGroundTruth:
    """The parts of a BOP dataset that scoring needs, loaded from ``root`` (scene-wise layout).

    Attributes:
        targets: list of ``{scene_id, im_id, obj_id, inst_count}``.
        scene_gt / scene_gt_info / scene_camera: per scene id, as :mod:`cogpose.data.bop_io` returns them.
        models_info: ``{obj_id: info}`` of ``models_dir`` (diameters, symmetries).
        im_width: image width in pixels (MSPD normalisation).
    """

    root: Path
    split: str
    models_dir: Path
    targets: list[dict]
    scene_gt: dict[int, dict]
    scene_gt_info: dict[int, dict]
    scene_camera: dict[int, dict]
    models_info: dict[int, dict]
    im_width: int
    max_sym_disc_step: float = 0.01
    _points: dict = field(default_factory=dict, repr=False)
    _syms: dict = field(default_factory=dict, repr=False)

    @classmethod
    def load(
        cls,
        root: str | Path,
        split: str = "test",
        targets_file: str | Path | None = None,
        models_dir: str | Path = "models_eval",
        max_sym_disc_step: float = 0.01,
    ) -> "BopGroundTruth":
        root = Path(root)
        if not root.is_dir():
            raise InputError(f"dataset {root}: not a directory")
        tpath = Path(targets_file) if targets_file is not None else root / "test_targets_bop19.json"
        if not tpath.is_absolute() and not tpath.is_file() and (root / tpath).is_file():
            tpath = root / tpath
        targets = bop_io.load_targets(tpath)
        mdir = Path(models_dir)
        if not mdir.is_absolute() and not mdir.is_dir():
            mdir = root / mdir
        if not (mdir / "models_info.json").is_file():
            raise InputError(f"models_dir {mdir}: no models_info.json there")
        models_info = bop_io.load_models_info(mdir / "models_info.json")
        scene_gt, scene_gt_info, scene_camera = {}, {}, {}
        for sid in sorted({t["scene_id"] for t in targets}):
            sdir = root / split / f"{sid:06d}"
            if not sdir.is_dir():
                raise InputError(f"dataset {root}: scene folder {sdir} of the targets is missing")
            scene_gt[sid] = bop_io.load_scene_gt(sdir / "scene_gt.json")
            scene_gt_info[sid] = bop_io.load_scene_gt_info(sdir / "scene_gt_info.json")
            scene_camera[sid] = bop_io.load_scene_camera(sdir / "scene_camera.json")
        for t in targets:
            sid, iid = t["scene_id"], t["im_id"]
            if iid not in scene_gt[sid] or iid not in scene_gt_info[sid] or iid not in scene_camera[sid]:
                raise InputError(f"dataset {root}: target scene {sid} image {iid} has no GT / gt_info / camera")
            if len(scene_gt_info[sid][iid]) != len(scene_gt[sid][iid]):
                raise InputError(f"dataset {root}: scene {sid} image {iid}: scene_gt_info and scene_gt differ in length")
            if t["obj_id"] not in models_info:
                raise InputError(f"models_dir {mdir}: no models_info entry for target object {t['obj_id']}")
        width = cls._image_width(root, split, targets)
        return cls(root, split, mdir, targets, scene_gt, scene_gt_info, scene_camera, models_info, width,
                   max_sym_disc_step)  # fmt: skip

    @staticmethod
    def _image_width(root: Path, split: str, targets: list[dict]) -> int:
        cam = root / "camera.json"
        if cam.is_file():
            info = bop_io.load_json(cam)
            if isinstance(info, dict) and "width" in info:
                return int(info["width"])
        from PIL import Image

        for t in targets:  # fall back to the size of any image of the split
            sdir = root / split / f"{t['scene_id']:06d}"
            for sub in ("rgb", "gray", "depth"):
                for ext in (".png", ".jpg", ".tif"):
                    p = sdir / sub / f"{t['im_id']:06d}{ext}"
                    if p.is_file():
                        with Image.open(p) as im:
                            return int(im.size[0])
        raise InputError(f"dataset {root}: image width unknown (no camera.json 'width' and no images)")

    def model_points(self, obj_id: int) -> np.ndarray:
        """Vertices float64[N, 3] (mm) of ``models_dir/obj_{obj_id:06d}.ply``."""
        if obj_id not in self._points:
            self._points[obj_id] = bop_io.load_ply(self.model_path(obj_id)).vertices
        return self._points[obj_id]

    def model_path(self, obj_id: int) -> Path:
        p = self.models_dir / f"obj_{obj_id:06d}.ply"
        if not p.is_file():
            raise InputError(f"models_dir {self.models_dir}: model {p.name} not found")
        return p

    def symmetries(self, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R_sym [S, 3, 3], t_sym [S, 3])`` of the object, identity included."""
        if obj_id not in self._syms:
            self._syms[obj_id] = bop_io.symmetry_arrays(self.models_info[obj_id], self.max_sym_disc_step)
        return self._syms[obj_id]

    def diameter(self, obj_id: int) -> float:
        return float(self.models_info[obj_id]["diameter"])

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        """Path of the test depth image, ``None`` when there is none."""
        sdir = self.root / self.split / f"{scene_id:06d}" / "depth"
        for ext in (".png", ".tif"):
            p = sdir / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        return None

    def check_depth(self) -> None:
        """InputError naming the first target image without a depth file (VSD needs all of them)."""
        for t in self.targets:
            if self.depth_path(t["scene_id"], t["im_id"]) is None:
                missing = sum(
                    1 for k in {(x["scene_id"], x["im_id"]) for x in self.targets} if self.depth_path(*k) is None
                )
                raise InputError(
                    f"dataset {self.root}: VSD needs the depth of every target image; {missing} are missing, e.g. "
                    f"scene {t['scene_id']} image {t['im_id']}; score without VSD: --metrics mssd,mspd"
                )

    def depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """Test depth float32[H, W] in mm (``png * depth_scale``); InputError when the file is missing."""
        p = self.depth_path(scene_id, im_id)
        if p is None:
            raise InputError(
                f"dataset {self.root}: VSD needs the depth of scene {scene_id} image {im_id}, which is missing; "
                "score without it: --metrics mssd,mspd"
            )
        from PIL import Image

        with Image.open(p) as im:
            d = np.asarray(im).astype(np.float32)
        return d * float(self.scene_camera[scene_id][im_id]["depth_scale"])

    def target_count(self) -> int:
        return int(sum(t["inst_count"] for t in self.targets))


# ------------------------------------------------------------------------------------------- errors


@dataclass
class ErrorRecord:
    """Errors of one estimate w.r.t. every GT instance of its object in its image.

    ``errors[gt_id]`` is float64[1] (MSSD as a fraction of the diameter, MSPD in 640-px-normalised pixels) or
    float64[len(taus)] (VSD).
    """

    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    errors: dict[int, np.ndarray]


def _group_estimates(estimates: Iterable[Estimate]) -> dict[tuple[int, int, int], list[tuple[int, Estimate]]]:
    grouped: dict[tuple[int, int, int], list[tuple[int, Estimate]]] = defaultdict(list)
    for e in estimates:
        key = (e.scene_id, e.im_id, e.obj_id)
        grouped[key].append((len(grouped[key]), e))
    return grouped


def compute_errors(
    gt: BopGroundTruth,
    estimates: Sequence[Estimate],
    metric: str,
    vsd_taus: Sequence[float] = M.BOP19_VSD_TAUS,
    vsd_delta: float = M.BOP19_VSD_DELTA,
    progress: bool = False,
) -> list[ErrorRecord]:
    """Errors of the top-``inst_count`` estimates of every target (see the module docstring)."""
    metric = metric.lower()
    if metric not in ("vsd", "mssd", "mspd", "add", "adi"):
        raise InputError(f"metrics: unknown metric {metric!r} (vsd, mssd, mspd, add, adi)")
    grouped = _group_estimates(estimates)
    # Targets grouped by image, so that the test depth and GT renderings are shared.
    by_image: dict[tuple[int, int], list[dict]] = defaultdict(list)
    for t in gt.targets:
        by_image[(t["scene_id"], t["im_id"])].append(t)
    renderer = None
    records: list[ErrorRecord] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(gt.targets), desc=f"errors {metric}", unit="target")
    for (sid, iid), im_targets in by_image.items():
        im_gt = gt.scene_gt[sid][iid]
        K = gt.scene_camera[sid][iid]["K"]
        depth_test = None
        gt_depth_cache: dict[int, np.ndarray] = {}
        for tgt in im_targets:
            obj_id = tgt["obj_id"]
            ests = grouped.get((sid, iid, obj_id), [])
            ests = sorted(ests, key=lambda x: x[1].score, reverse=True)[: tgt["inst_count"]]
            if bar is not None:
                bar.update(1)
            if not ests:
                continue
            gt_ids = [g for g, x in enumerate(im_gt) if x["obj_id"] == obj_id]
            if metric == "vsd" and depth_test is None:
                depth_test = gt.depth(sid, iid)
            if metric == "vsd" and renderer is None:
                from cogpose.eval.renderer import DepthRenderer

                renderer = DepthRenderer(depth_test.shape[1], depth_test.shape[0])
            if metric == "vsd" and not renderer.has_object(obj_id):
                renderer.add_object(obj_id, gt.model_path(obj_id))
            diameter = gt.diameter(obj_id)
            for est_id, e in ests:
                errs: dict[int, np.ndarray] = {}
                for g in gt_ids:
                    R_g, t_g = im_gt[g]["R"], im_gt[g]["t"]
                    if metric == "mssd":
                        if np.linalg.norm(e.t - t_g) >= diameter:
                            val = [math.inf]
                        else:
                            val = [M.mssd(e.R, e.t, R_g, t_g, gt.model_points(obj_id), gt.symmetries(obj_id)) / diameter]
                    elif metric == "mspd":
                        val = [M.mspd(e.R, e.t, R_g, t_g, K, gt.model_points(obj_id), gt.symmetries(obj_id))
                               * 640.0 / gt.im_width]  # fmt: skip
                    elif metric == "add":
                        val = [M.add(e.R, e.t, R_g, t_g, gt.model_points(obj_id)) / diameter]
                    elif metric == "adi":
                        val = [M.adi(e.R, e.t, R_g, t_g, gt.model_points(obj_id)) / diameter]
                    else:  # vsd
                        if not M.overlapping_sphere_projections(0.5 * diameter, e.t, t_g):
                            val = [1.0] * len(vsd_taus)
                        else:
                            if g not in gt_depth_cache:
                                gt_depth_cache[g] = renderer.render(obj_id, R_g, t_g, K)
                            val = M.vsd(e.R, e.t, R_g, t_g, depth_test, K, vsd_delta, vsd_taus, diameter, renderer,
                                        obj_id, depth_gt=gt_depth_cache[g])  # fmt: skip
                    errs[g] = np.asarray(val, dtype=np.float64)
                records.append(ErrorRecord(sid, iid, obj_id, est_id, e.score, errs))
    if bar is not None:
        bar.close()
    return records


# ----------------------------------------------------------------------------------------- matching


def valid_gt_masks(gt: BopGroundTruth) -> dict[tuple[int, int], list[bool]]:
    """``{(scene_id, im_id): [valid per gt_id]}`` for the target images (``visib_gt_min = -1`` rule)."""
    im_targets: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in gt.targets:
        im_targets[(t["scene_id"], t["im_id"])][t["obj_id"]] = t["inst_count"]
    out = {}
    for (sid, iid), to_add in im_targets.items():
        im_gt = gt.scene_gt[sid][iid]
        info = gt.scene_gt_info[sid][iid]
        to_add = dict(to_add)
        order = sorted(range(len(im_gt)), key=lambda g: info[g]["visib_fract"], reverse=True)
        valid = [False] * len(im_gt)
        for g in order:
            o = im_gt[g]["obj_id"]
            if to_add.get(o, 0) > 0:
                valid[g] = True
                to_add[o] -= 1
        out[(sid, iid)] = valid
    return out


def match_poses(records: Sequence[ErrorRecord], threshold: float, valid: Sequence[bool], elem: int = 0) -> dict[int, int]:
    """Greedy matching of one (image, object): ``{gt_id: index into records}``.

    Records are taken in decreasing score order; each picks the valid, unmatched GT with the lowest
    ``errors[gt_id][elem]`` below ``threshold`` (strict), as bop_toolkit ``pose_matching.match_poses``.
    """
    order = sorted(range(len(records)), key=lambda i: records[i].score, reverse=True)
    matched: dict[int, int] = {}
    for i in order:
        best_g, best_e = -1, threshold
        for g, err in records[i].errors.items():
            if not valid[g] or g in matched:
                continue
            if err[elem] < best_e:
                best_g, best_e = g, err[elem]
        if best_g >= 0:
            matched[best_g] = i
    return matched


def recalls_for_threshold(
    gt: BopGroundTruth,
    records: Sequence[ErrorRecord],
    threshold: float,
    valid: dict[tuple[int, int], list[bool]],
    elem: int = 0,
) -> tuple[float, dict[int, tuple[int, int]]]:
    """Recall over all valid GT and ``{obj_id: (true positives, valid GT)}`` for one threshold."""
    by_key: dict[tuple[int, int, int], list[ErrorRecord]] = defaultdict(list)
    for r in records:
        by_key[(r.scene_id, r.im_id, r.obj_id)].append(r)
    tars: dict[int, int] = defaultdict(int)
    tps: dict[int, int] = defaultdict(int)
    for (sid, iid), vmask in valid.items():
        im_gt = gt.scene_gt[sid][iid]
        for g, ok in enumerate(vmask):
            if ok:
                tars[im_gt[g]["obj_id"]] += 1
        for obj_id in {x["obj_id"] for x in im_gt}:
            recs = by_key.get((sid, iid, obj_id))
            if not recs:
                continue
            for g in match_poses(recs, threshold, vmask, elem):
                tps[obj_id] += 1
    total_tars = sum(tars.values())
    recall = sum(tps.values()) / total_tars if total_tars else 0.0
    return recall, {o: (tps.get(o, 0), n) for o, n in tars.items()}


# ------------------------------------------------------------------------------------------ scoring


def _metric_key(metric: str) -> str:
    return "AR_" + metric.upper()


def score_estimates(
    gt: BopGroundTruth,
    estimates: Sequence[Estimate],
    metrics: Sequence[str] = ALL_METRICS,
    vsd_taus: Sequence[float] = M.BOP19_VSD_TAUS,
    vsd_thresholds: Sequence[float] = M.BOP19_VSD_THRESHOLDS,
    mssd_thresholds: Sequence[float] = M.BOP19_MSSD_THRESHOLDS,
    mspd_thresholds: Sequence[float] = M.BOP19_MSPD_THRESHOLDS,
    vsd_delta: float = M.BOP19_VSD_DELTA,
    progress: bool = False,
    records_out: dict | None = None,
) -> dict:
    """Score estimates against ``gt`` -> a JSON-ready dict.

    ``records_out``, when given, receives ``{metric: [ErrorRecord, ...]}`` (the per-estimate errors, e.g. for
    per-pair analyses) so that callers need not compute the errors a second time.

    Keys: ``AR_<METRIC>`` for each metric, ``AR`` (mean of AR_VSD, AR_MSSD, AR_MSPD; ``None`` unless all three
    were computed), ``AR_mean_of_computed``, ``recalls`` (per metric: ``{threshold: recall}``, VSD per tau),
    ``per_object`` (``{obj_id: {AR_<METRIC>..., AR, n_targets}}``), ``n_targets``, ``n_estimates``,
    ``n_estimates_evaluated``, ``time_per_image`` (mean of the per-image times, -1 when unknown).
    """
    metrics = [m.strip().lower() for m in metrics if m.strip()]
    for m in metrics:
        if m not in ("vsd", "mssd", "mspd", "add", "adi"):
            raise InputError(f"metrics: unknown metric {m!r} (vsd, mssd, mspd, add, adi)")
    if "vsd" in metrics:
        gt.check_depth()
    valid = valid_gt_masks(gt)
    out: dict = {"metrics": metrics, "recalls": {}, "per_object": {}}
    obj_ar: dict[int, dict[str, float]] = defaultdict(dict)
    obj_n: dict[int, int] = {}
    n_eval = 0
    for m in metrics:
        records = compute_errors(gt, estimates, m, vsd_taus=vsd_taus, vsd_delta=vsd_delta, progress=progress)
        n_eval = max(n_eval, len(records))
        if records_out is not None:
            records_out[m] = records
        if m == "vsd":
            settings = [(f"tau={tau:.3f}", i, th) for i, tau in enumerate(vsd_taus) for th in vsd_thresholds]
        else:
            ths = {"mssd": mssd_thresholds, "mspd": mspd_thresholds}.get(m, mssd_thresholds)
            settings = [(None, 0, th) for th in ths]
        recalls = []
        obj_recalls: dict[int, list[float]] = defaultdict(list)
        table: dict = {}
        for tau_key, elem, th in settings:
            rec, per_obj = recalls_for_threshold(gt, records, th, valid, elem)
            recalls.append(rec)
            if tau_key is None:
                table[f"{th:g}"] = rec
            else:
                table.setdefault(tau_key, {})[f"{th:g}"] = rec
            for o, (tp, n) in per_obj.items():
                obj_recalls[o].append(tp / n if n else 0.0)
                obj_n[o] = n
        out[_metric_key(m)] = float(np.mean(recalls)) if recalls else 0.0
        out["recalls"][m] = table
        for o, rs in obj_recalls.items():
            obj_ar[o][_metric_key(m)] = float(np.mean(rs))
    bop = [out.get(_metric_key(m)) for m in ALL_METRICS]
    out["AR"] = float(np.mean(bop)) if all(v is not None for v in bop) else None
    computed = [out[_metric_key(m)] for m in metrics if m in ALL_METRICS]
    out["AR_mean_of_computed"] = float(np.mean(computed)) if computed else None
    for o in sorted(obj_ar):
        row = dict(obj_ar[o])
        vals = [row[_metric_key(m)] for m in metrics if m in ALL_METRICS]
        row["AR"] = float(np.mean(vals)) if vals else None
        row["n_targets"] = obj_n.get(o, 0)
        out["per_object"][str(o)] = row
    out["n_targets"] = gt.target_count()
    out["n_valid_gt"] = int(sum(sum(v) for v in valid.values()))
    out["n_estimates"] = len(estimates)
    out["n_estimates_evaluated"] = n_eval
    try:
        times = times_per_image(estimates)
        tv = list(times.values())
        out["time_per_image"] = float(np.mean(tv)) if tv and all(t >= 0 for t in tv) else -1.0
    except InputError as exc:
        out["time_per_image"] = -1.0
        out["time_warning"] = str(exc)
    return out


def score_results_file(
    dataset: str | Path,
    results: str | Path,
    metrics: Sequence[str] = ALL_METRICS,
    targets_file: str | Path | None = None,
    models_dir: str | Path = "models_eval",
    split: str = "test",
    progress: bool = False,
    **kwargs,
) -> dict:
    """Load a BOP dataset and a results CSV and :func:`score_estimates` them."""
    gt = BopGroundTruth.load(dataset, split=split, targets_file=targets_file, models_dir=models_dir)
    ests = read_results(results)
    out = score_estimates(gt, ests, metrics, progress=progress, **kwargs)
    out = {"dataset": str(dataset), "results": str(results), "split": split, "models_dir": str(gt.models_dir), **out}
    return out


def per_object_markdown(scores: dict, names: dict[int, str] | None = None) -> str:
    """The per-object table (paper style) of :func:`score_estimates` output as markdown."""
    metrics = [m for m in scores.get("metrics", []) if m in ALL_METRICS]
    cols = [_metric_key(m) for m in metrics]
    head = "| object | targets | " + " | ".join(c.replace("_", " ") for c in cols) + " | AR |"
    sep = "|---|---:|" + "---:|" * (len(cols) + 1)
    lines = [head, sep]

    def f(x):
        return "-" if x is None else f"{100 * x:.1f}"

    for o, row in sorted(scores.get("per_object", {}).items(), key=lambda kv: int(kv[0])):
        name = (names or {}).get(int(o), str(o))
        lines.append(f"| {name} | {row.get('n_targets', 0)} | " + " | ".join(f(row.get(c)) for c in cols)
                     + f" | {f(row.get('AR'))} |")  # fmt: skip
    mean_row = [scores.get(c) for c in cols]
    overall = scores.get("AR") if scores.get("AR") is not None else scores.get("AR_mean_of_computed")
    lines.append(f"| **all** | {scores.get('n_targets', 0)} | " + " | ".join(f(x) for x in mean_row)
                 + f" | {f(overall)} |")  # fmt: skip
    return "\n".join(lines) + "\n"
