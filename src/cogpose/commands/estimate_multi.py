"""``cogpose estimate`` with several ``--reference`` folders (:mod:`cogpose.multiref`).

Each reference folder must hold ``reference_pose.json`` (the object pose in that reference camera, model ->
camera, mm; any form of :func:`cogpose.checks.parse_pose`), so that all references share the object's model frame.
The query is estimated against every reference in one batched call; the best-scored reference wins (``--fuse``:
score-weighted average over the references that agree with it) and the result is the object pose in the query
camera. A reference that fails the pair checks (sensor range, planar cloud, a size more than 3x off the
query's) is skipped with a warning; a missing or invalid file is an error naming it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError


def _load_references(paths: list[str]) -> list[Any]:
    from cogpose.commands.pose_io import load_view

    refs = []
    for p in paths:
        view = load_view(p, None, "reference")
        if view.pose is None:
            raise InputError(
                f"{Path(p) / 'reference_pose.json'}: file not found; with several --reference folders each needs the "
                "object pose in its camera ({\"T_cam_model\": 4x4} or {\"R\": 3x3, \"t\": 3}, mm)"
            )
        refs.append(view)
    return refs


def run_multi(args: argparse.Namespace) -> int:
    from cogpose.checks import check_pair
    from cogpose.device import resolve_device
    from cogpose.commands.pose_io import (_check_output_paths, _estimator_info, load_view, overlap_fraction,
                                          write_and_report)
    from cogpose.geometry.transforms import pose_errors
    from cogpose.multiref import estimate_multi

    for opt, val in (("--reference-pose", args.reference_pose), ("--reference-mask", args.reference_mask)):
        if val:
            raise InputError(f"{opt}: only with one --reference; with several, each folder holds its own "
                             "reference_pose.json and mask.png")
    _check_output_paths(args)
    device = resolve_device(args.device, name="--device")
    query = load_view(args.query, args.mask, "query")
    refs = _load_references(args.reference)
    used, used_paths, skipped, warnings = [], [], [], []
    for view, path in zip(refs, args.reference):
        try:
            report = check_pair(query, view, allow_scale_mismatch=args.allow_scale_mismatch)
        except InputError as exc:
            skipped.append({"reference": str(path), "reason": str(exc)})
            print(f"cogpose estimate: warning: reference {path} skipped: {exc}", file=sys.stderr)
            continue
        warnings += [f"{path}: {w}" for w in report.warnings]
        used.append(view)
        used_paths.append(str(path))
    for w in warnings:
        print(f"cogpose estimate: warning: {w}", file=sys.stderr)
    if not used:
        raise InputError(f"all {len(refs)} references failed the pair checks (first: {skipped[0]['reason']})")

    from cogpose.estimator import PoseEstimator

    t0 = time.perf_counter()
    estimator = PoseEstimator.from_pretrained(args.checkpoint, device=device, seed=args.seed, pipeline=args.pipeline)
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    multi = estimate_multi(estimator, query, used, fuse=args.fuse)
    t_est = time.perf_counter() - t1
    win = multi.winner_reference

    import cogpose

    backbone, checkpoint = _estimator_info(estimator)
    per_ref = []
    for r, path in zip(multi.references, used_paths):
        d = {"reference": path, **r.to_json(), "overlap": overlap_fraction(r.result.conf_query)}
        if query.pose is not None:
            d["rotation_error_deg"], d["translation_error_mm"] = map(float, pose_errors(r.T_query_model, query.pose))
        per_ref.append(d)
    T = multi.T_query_model
    doc: dict[str, Any] = {
        "cogpose_version": cogpose.__version__,
        "convention": "object_pose: x_query = R @ x_model + t (model -> query camera, mm); T_query_reference: "
                      "x_query = R @ x_reference + t of the winning reference",
        "query": str(args.query),
        "query_mask": str(args.mask) if args.mask else None,
        "references": used_paths,
        "object_pose": {"frame": "model -> query camera (x_query = R @ x_model + t, mm)", "T_cam_model": T.tolist(),
                        "R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()},
        "score": multi.score,
        "winner": {"index": multi.winner, "reference": used_paths[multi.winner], "name": win.name},
        "reason": multi.reason,
        "fused": multi.fused,
        "n_fused": multi.n_fused,
        "T_query_reference": win.T_query_reference.tolist(),
        "overlap": overlap_fraction(win.result.conf_query),
        "per_reference": per_ref,
        "skipped": skipped,
        "timings": {"load_model": t_load, "estimate_all": t_est, "per_reference": t_est / len(used)},
        "backbone": backbone,
        "checkpoint": checkpoint,
        "device": str(device),
        "warnings": warnings + [f"{s['reference']} skipped: {s['reason']}" for s in skipped],
    }
    if query.pose is not None:
        re, te = map(float, pose_errors(T, query.pose))
        doc["ground_truth"] = {"T_cam_model": np.asarray(query.pose).tolist(), "rotation_error_deg": re,
                               "translation_error_mm": te}

    lines = []
    for d in per_ref:
        err = (f"  error {d['rotation_error_deg']:.2f} deg {d['translation_error_mm']:.1f} mm"
               if "rotation_error_deg" in d else "")
        mark = "*" if d["index"] == multi.winner else ("+" if d["fused"] else " ")
        lines.append(f"{mark} {d['reference']}: score {d['score']:.3f}{err}")
    lines.append(f"winner {used_paths[multi.winner]}: {multi.reason}")
    if "ground_truth" in doc:
        gt = doc["ground_truth"]
        lines.append(f"object pose error vs GT: rotation {gt['rotation_error_deg']:.2f} deg, "
                     f"translation {gt['translation_error_mm']:.1f} mm")
    ref_view = used[multi.winner]
    T_gt = None if query.pose is None else np.asarray(query.pose) @ np.linalg.inv(ref_view.pose)
    write_and_report(args, query, ref_view, win.result, T_gt, doc, lines)
    return 0
