"""``cogpose demo``: estimate the pose of the embedded demo pair and compare it with the known truth.

The pair (:mod:`cogpose.demo_scene`) is rendered on the fly from a real scanned, textured object shipped in the
package (the YCB toy airplane, CC-BY-4.0; the shipped checkpoint never saw it), the query camera turned by 60..75
deg, so the demo needs no data. It prints the estimated reference -> query transform, the score and the rotation
/ translation error against the true relative pose, and writes one picture with the pose overlay (estimate blue,
truth white), the confidence maps and the matches.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

HELP = "run COG on a built-in rendered pair (no data needed): prints pose, score and error, writes a picture"

DEFAULT_PANEL = "cogpose_demo.png"
PANEL_FILE = "panel.png"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", default=None,
                        help=f"write DIR/result.json, DIR/{PANEL_FILE} (overlay, confidence maps and matches in one "
                             f"picture) and DIR/overlay.png (default: only the picture, as ./{DEFAULT_PANEL})")
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the demo pair (relative pose, noise)")
    from cogpose.demo_scene import DEFAULT_OBJECT, OBJECTS

    parser.add_argument("--object", choices=list(OBJECTS), default=DEFAULT_OBJECT,
                        help="airplane (default): the shipped YCB 072-a toy airplane scan; procedural: the earlier "
                             "procedurally generated object")
    parser.add_argument("--pipeline", choices=["full", "paper"], default="full",
                        help="full (default): the network, then hypotheses, verification and an ICP polish; "
                             "paper: exactly the paper's inference (one coarse and one fine pass)")
    parser.add_argument("--checkpoint", metavar="PATH", default=None,
                        help="model checkpoint (default: the shipped cogpose/assets/cog_default.pt)")
    parser.add_argument("--all-pictures", action="store_true",
                        help="with --out also write heatmap.png, matches.png and clouds.png")
    parser.add_argument("--save-views", action="store_true",
                        help="with --out also write the pair as DIR/query/ and DIR/reference/ view folders "
                             "(to try `cogpose estimate` on them)")


def run(args: argparse.Namespace) -> int:
    from cogpose.checks import check_pair
    from cogpose.device import resolve_device
    from cogpose.commands.pose_io import dumps, overlap_fraction
    from cogpose.geometry.transforms import pose_errors
    from cogpose.demo_scene import make_demo_pair
    from cogpose.vis.common import atomic_write_bytes, encode_png
    from cogpose.vis.panel import make_panel
    from cogpose.vis.report import PICTURE_FILES, make_pictures

    device = resolve_device(args.device, name="--device")
    from cogpose.estimator import PoseEstimator

    # load the model first: a missing / bad checkpoint fails before any rendering
    t1 = time.perf_counter()
    estimator = PoseEstimator.from_pretrained(args.checkpoint, device=device, seed=args.seed, pipeline=args.pipeline)
    t_load = time.perf_counter() - t1
    t0 = time.perf_counter()
    pair = make_demo_pair(args.seed, which=args.object)
    t_render = time.perf_counter() - t0
    check_pair(pair.query, pair.reference)
    licence = f" ({pair.licence})" if pair.licence else ""
    print(f"demo pair: {pair.object_name}{licence} rendered at 640x480, true relative rotation "
          f"{pair.rotation_deg:.1f} deg ({t_render:.1f} s); model {estimator.backbone_name} backbone, "
          f"{estimator.checkpoint}")
    result = estimator.estimate(pair.query, pair.reference)
    T = np.asarray(result.T, dtype=np.float64)
    rot_err, trans_err = map(float, pose_errors(T, pair.T_q_r))
    timings = {"render": t_render, "load_model": t_load}
    timings.update({str(k): float(v) for k, v in (getattr(result, "timings", None) or {}).items()})

    np.set_printoptions(precision=4, suppress=True)
    print("estimated T_query_reference (x_q = R x_r + t, mm):")
    print(T)
    print(f"score {float(result.score):.3f}  overlap {overlap_fraction(result.conf_query):.2f}")
    print(f"error vs truth: rotation {rot_err:.2f} deg, translation {trans_err:.1f} mm")

    title = [f"cogpose demo: {pair.object_name}{licence}, seed {args.seed}, true relative rotation "
             f"{pair.rotation_deg:.1f} deg",
             f"error vs truth: rotation {rot_err:.2f} deg, translation {trans_err:.1f} mm; "
             f"score {float(result.score):.3f} ({estimator.backbone_name}, {args.pipeline} pipeline)"]
    panel = make_panel(pair.query, pair.reference, result, T_gt=pair.T_q_r, title=title)
    files: dict[Path, bytes] = {}
    if args.out:
        out = Path(args.out)
        doc = {
            "convention": "x_query = R @ x_reference + t (reference camera -> query camera, millimetres)",
            "object": pair.object_name,
            "object_licence": pair.licence or None,
            "object_attribution": pair.attribution or None,
            "object_held_out": pair.held_out or None,
            "seed": args.seed,
            "T_query_reference_estimated": T.tolist(),
            "T_query_reference_true": pair.T_q_r.tolist(),
            "R": T[:3, :3].tolist(),
            "t": T[:3, 3].tolist(),
            "score": float(result.score),
            "overlap": overlap_fraction(result.conf_query),
            "rotation_error_deg": rot_err,
            "translation_error_mm": trans_err,
            "true_rotation_deg": pair.rotation_deg,
            "timings": timings,
            "device": str(device),
        }
        files[out / "result.json"] = (dumps(doc) + "\n").encode("utf-8")
        files[out / PANEL_FILE] = encode_png(panel)
        which = list(PICTURE_FILES) if args.all_pictures else ["overlay"]
        for name, img in make_pictures(pair.query, pair.reference, result, T_gt=pair.T_q_r, which=which).items():
            files[out / PICTURE_FILES[name]] = encode_png(img)
    else:
        files[Path(DEFAULT_PANEL)] = encode_png(panel)
    for path, data in files.items():
        atomic_write_bytes(data, path)
    if args.out and args.save_views:
        pair.query.to_folder(Path(args.out) / "query")
        pair.reference.to_folder(Path(args.out) / "reference")
    print("wrote " + ", ".join(str(p) for p in files)
          + (f", {Path(args.out) / 'query'}/, {Path(args.out) / 'reference'}/" if args.out and args.save_views else ""))
    print("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    return 0
