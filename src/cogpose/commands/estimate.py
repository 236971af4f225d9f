"""``cogpose estimate``: the relative pose between a query and a reference RGB-D view of one object.

Each view is a folder in the :class:`~cogpose.data.views.RGBDView` layout (``rgb.png``, ``depth.png``,
``mask.png``, ``camera.json``; see docs/USAGE.md). The result is the reference camera -> query camera transform
``x_q = R x_r + t`` (mm). With the object pose in the reference camera (``--reference-pose`` or the reference
folder's ``reference_pose.json``) the object pose in the query camera ``T_q_model = T_q_r T_r_model`` is
reported too, and when the query folder also holds its GT pose the error against it.

Nothing is written before the estimate succeeded, and every file is written atomically
(:mod:`cogpose.commands.pose_io`), so an error never leaves a partial ``pose.json`` or picture behind.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from cogpose.commands.pose_io import (  # noqa: F401  (re-exported: the command's helpers)
    OVERLAP_CONF,
    _check_output_paths,
    build_result_json,
    dumps,
    load_mask_file,
    load_view,
    mask_source,
    overlap_fraction,
    write_and_report,
)
from cogpose.errors import InputError

HELP = "estimate the pose between a query and a reference RGB-D view folder (rgb/depth/mask/camera.json)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--query", required=True, metavar="DIR", help="query view folder")
    parser.add_argument("--reference", required=True, metavar="DIR", action="append",
                        help="reference view folder; repeat it for several references of the object, each with its "
                             "reference_pose.json: the best-scored one wins (docs/USAGE.md, several references)")
    parser.add_argument("--fuse", action="store_true",
                        help="with several references: average the pose over the references that agree with the "
                             "winner, weighted by score (default: the winner's pose)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the result JSON here (default: print it to stdout)")
    parser.add_argument("--vis", metavar="PNG", default=None, help="write the pose overlay picture here")
    parser.add_argument("--vis-dir", metavar="DIR", default=None,
                        help="write all pictures here: overlay.png, heatmap.png, matches.png, clouds.png")
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    parser.add_argument("--pipeline", choices=["full", "paper"], default="full",
                        help="full (default): the network, then hypotheses, verification and an ICP polish; "
                             "paper: exactly the paper's inference (one coarse and one fine pass)")
    parser.add_argument("--novel-views", choices=["off", "on", "refine"], default="off",
                        help="describe the reference from re-rendered viewpoints and match the query to the one that "
                             "agrees (cogpose.features.novel_view; ~2 s more per reference on a CPU): for views far "
                             "apart; refine: also render it by the query's camera (default: off)")
    parser.add_argument("--robust-solve", type=int, default=0, metavar="ITERS",
                        help="the network's fine pose from its plan's hard matches, reweighted ITERS times "
                             "(model conf matching.robust_iters; 0, the default: the paper's soft solve); "
                             "with --pipeline paper it solves more pairs far apart (docs/FEATURES.md)")
    parser.add_argument("--checkpoint", metavar="PATH", default=None,
                        help="model checkpoint (default: the shipped cogpose/assets/cog_default.pt)")
    parser.add_argument("--reference-pose", metavar="JSON", default=None,
                        help="object pose in the reference camera (model -> reference camera 4x4, mm) to also "
                             "output the object pose in the query camera (default: DIR/reference_pose.json of "
                             "--reference when present)")
    parser.add_argument("--mask", metavar="FILE", default=None,
                        help="query mask instead of QUERY/mask.png: an image or a COCO-RLE JSON")
    parser.add_argument("--reference-mask", metavar="FILE", default=None,
                        help="reference mask instead of REFERENCE/mask.png: an image or a COCO-RLE JSON")
    for role in ("query", "reference"):
        parser.add_argument(f"--{role}-box", metavar="X0,Y0,X1,Y1", default=None,
                            help=f"segment the {role} object from depth inside this box (pixels, corners inclusive) "
                                 f"instead of reading a mask (cogpose segment); overrides {role.upper()}/mask.png")
        parser.add_argument(f"--{role}-point", metavar="U,V", default=None,
                            help=f"segment the {role} object under this pixel from depth (cogpose segment)")
        parser.add_argument(f"--{role}-camera", metavar="FILE", default=None,
                            help=f"{role} intrinsics file instead of the folder's camera.json / camera_info.yaml / "
                                 "calibration.yaml (ROS CameraInfo and OpenCV YAML/JSON accepted)")
    parser.add_argument("--allow-scale-mismatch", action="store_true",
                        help="only warn when the two clouds differ in size by more than 3x")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point sampling (default 0)")
    parser.add_argument("--points", metavar="N_FINE,N_COARSE", default=None,
                        help="points per view for the fine / coarse phase (default: the checkpoint's, 1024,256 for "
                             "the shipped one; 512,128 is ~2.3x faster and a little less accurate above 90 deg)")


# ------------------------------------------------------------------------------------------------ inputs
def parse_points(text: str | None) -> dict[str, int]:
    """``"1024,256"`` -> ``{"n_fine": 1024, "n_coarse": 256}`` (``{}`` for None); InputError naming ``--points``."""
    if text is None:
        return {}
    parts = [p.strip() for p in str(text).split(",")]
    try:
        n_fine, n_coarse = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--points: expected N_FINE,N_COARSE (two integers, e.g. 512,128), got {text!r}") from None
    if n_fine < 3 or n_coarse < 3 or n_coarse > n_fine:
        raise InputError(f"--points: need 3 <= N_COARSE <= N_FINE, got {n_fine},{n_coarse}")
    return {"n_fine": n_fine, "n_coarse": n_coarse}


def robust_solve(iters: int) -> dict:
    """``--robust-solve ITERS`` -> the model conf override ``{"matching": {"robust_iters": ITERS}}`` (``{}`` for
    0: the checkpoint's own); InputError naming the option for a negative count."""
    if iters < 0:
        raise InputError(f"--robust-solve: expected a number of reweighting rounds >= 0, got {iters}")
    return {"matching": {"robust_iters": int(iters)}} if iters else {}


def run(args: argparse.Namespace) -> int:
    from cogpose.checks import check_pair, load_pose_file
    from cogpose.device import resolve_device

    if isinstance(args.reference, list):  # --reference may be repeated
        if len(args.reference) > 1:
            from cogpose.commands.estimate_multi import run_multi

            return run_multi(args)
        args.reference = args.reference[0]
    _check_output_paths(args)
    device = resolve_device(args.device, name="--device")
    query = load_view(args.query, args.mask, "query", args.query_camera, args.query_box, args.query_point)
    reference = load_view(args.reference, args.reference_mask, "reference", args.reference_camera,
                          args.reference_box, args.reference_point)
    T_r_model = None
    pose_source = None
    if args.reference_pose:
        T_r_model = load_pose_file(args.reference_pose)
        pose_source = str(args.reference_pose)
    elif reference.pose is not None:
        T_r_model = np.asarray(reference.pose, dtype=np.float64)
        pose_source = str(Path(args.reference) / "reference_pose.json")
    from cogpose.detect import mask_query, needs_mask

    detected = needs_mask(query)
    if detected:  # no query mask and no prompt: find the reference's object in the query first
        query = mask_query(None, query, reference)
        print(f"cogpose estimate: no query mask: {query.sources['mask']}", file=sys.stderr)
    report = check_pair(query, reference, allow_scale_mismatch=args.allow_scale_mismatch)
    for w in report.warnings:
        print(f"cogpose estimate: warning: {w}", file=sys.stderr)

    from cogpose.estimator import PoseEstimator

    t0 = time.perf_counter()
    estimator = PoseEstimator.from_pretrained(args.checkpoint, device=device, seed=args.seed, pipeline=args.pipeline,
                                              novel_views={"off": False, "on": True}.get(args.novel_views, "refine"),
                                              **robust_solve(args.robust_solve), **parse_points(args.points))  # fmt: skip
    t_load = time.perf_counter() - t0
    result = estimator.estimate(query, reference)
    sources = {"query": str(args.query), "reference": str(args.reference),
               "query_mask": mask_source("query", args.mask, args.query_box, args.query_point),
               "reference_mask": mask_source("reference", args.reference_mask, args.reference_box,
                                             args.reference_point),
               "query_camera": str(args.query_camera) if args.query_camera else None,
               "reference_camera": str(args.reference_camera) if args.reference_camera else None,
               "reference_pose_source": pose_source}
    doc = build_result_json(query, reference, result, estimator, device, report, T_r_model, sources)
    doc["timings"].setdefault("load_model", t_load)
    if detected:
        doc["query_mask"], doc["detection"] = query.sources["mask"], query.detection.summary()

    T_gt = None
    if query.pose is not None and T_r_model is not None:
        T_gt = np.asarray(doc["ground_truth"]["T_query_reference"])
    lines = [f"score {doc['score']:.3f}  overlap {doc['overlap']:.2f}  "
             f"t = {np.round(np.asarray(doc['T_query_reference'])[:3, 3], 1).tolist()} mm"]
    if detected:
        lines.insert(0, f"query mask: {query.sources['mask']}")
    if len(doc["alternatives"]) > 1:
        alt = doc["alternatives"][1:]
        lines.append(f"alternatives: {len(alt)} other distinct poses, scores "
                     + " / ".join(f"{a['score']:.3f}" for a in alt) + ", "
                     + " / ".join(f"{a['rotation_from_returned_deg']:.0f}" for a in alt) + " deg from this one")
    if doc["ambiguous"]:
        from cogpose.inference.ambiguity import REMEDY

        lines.append(f"ambiguous: {doc['ambiguity']['reason']}; one reference may not decide this pair: {REMEDY}")
    if "ground_truth" in doc:
        gt = doc["ground_truth"]
        lines.append(f"error vs GT: rotation {gt['rotation_error_deg']:.2f} deg, translation {gt['translation_error_mm']:.1f} mm")
    write_and_report(args, query, reference, result, T_gt, doc, lines)
    return 0
