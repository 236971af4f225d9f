"""``cogpose track``: the pose of one object through a sequence of frames, against one reference view.

The first frame is estimated from scratch; each later frame starts from the previous frame's pose (the fine
phase + verification + ICP polish, :meth:`PoseEstimator.refine`) and is estimated again from scratch when its
score drops below ``--reinit-score`` (:mod:`cogpose.track`). Frames are a folder of view folders (sorted by
name) or one object in a BOP scene. Writes ``OUT/poses.jsonl`` (one line per frame), ``OUT/summary.json``
(frames per second, re-initialisations, errors against GT when the frames carry it), a BOP19 CSV of the object
poses (when the reference has ``reference_pose.json``) and ``OUT/overlay.gif``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from cogpose.errors import InputError

HELP = "track an object through a sequence of RGB-D frames (view folders or a BOP scene) against one reference"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", metavar="DIR", help="folder of view folders (rgb/depth/mask/camera.json), sorted by name")
    src.add_argument("--bop-scene", metavar="DIR", help="a BOP scene folder (.../SPLIT/SCENEID) with scene_gt.json")
    parser.add_argument("--obj-id", type=int, default=None,
                        help="object id: which object of the BOP scene (required with --bop-scene); with --frames the "
                             "obj_id of the CSV rows (default: the frames' view.json, else 1)")
    parser.add_argument("--mask", choices=["visib", "full"], default="visib",
                        help="with --bop-scene: GT mask_visib/ (default) or mask/")
    parser.add_argument("--reference", required=True, metavar="DIR", help="reference view folder")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: poses.jsonl, summary.json, the BOP CSV, overlay.gif")
    parser.add_argument("--reinit-score", type=float, default=None, metavar="S",
                        help="estimate a frame again from scratch when its tracked score is below S "
                             "(default 0.2; 1 = every frame, 0 = never)")
    parser.add_argument("--no-gif", action="store_true", help="do not write overlay.gif")
    parser.add_argument("--gif-fps", type=float, default=5.0, help="frames per second of the GIF (default 5)")
    parser.add_argument("--gif-width", type=int, default=480, help="GIF frames are scaled down to this width (default 480)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    parser.add_argument("--pipeline", choices=["full", "paper"], default="full",
                        help="full (default) or paper (network only; tracked frames then run the fine phase only)")
    parser.add_argument("--checkpoint", metavar="PATH", default=None,
                        help="model checkpoint (default: the shipped cogpose/assets/cog_default.pt)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point sampling (default 0)")


def run(args: argparse.Namespace) -> int:
    from cogpose.checks import check_view
    from cogpose.device import resolve_device
    from cogpose.commands.pose_io import _estimator_info, dumps, load_view
    from cogpose.track import (DEFAULT_REINIT_SCORE, frames_from_bop_scene, frames_from_folder, overlay_frame,
                               track_sequence, write_gif, write_jsonl)

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if args.gif_fps <= 0 or args.gif_width < 16:
        raise InputError(f"--gif-fps {args.gif_fps} / --gif-width {args.gif_width}: need fps > 0 and width >= 16")
    reinit = DEFAULT_REINIT_SCORE if args.reinit_score is None else float(args.reinit_score)
    device = resolve_device(args.device, name="--device")
    reference = load_view(args.reference, None, "reference")
    check_view(reference, "reference")
    skipped: list[int] = []
    csv_name = "poses.csv"
    if args.bop_scene:
        if args.obj_id is None:
            raise InputError("--bop-scene: give the object with --obj-id N")
        frames, skipped = frames_from_bop_scene(args.bop_scene, args.obj_id, mask=args.mask)
        from cogpose.eval.results_io import bop_dataset_name, result_filename

        scene = Path(args.bop_scene).resolve()
        csv_name = result_filename("cogtrack", bop_dataset_name(scene.parent.parent), scene.parent.name.split("_")[0])
    else:
        frames = frames_from_folder(args.frames)

    from cogpose.estimator import PoseEstimator

    t0 = time.perf_counter()
    estimator = PoseEstimator.from_pretrained(args.checkpoint, device=device, seed=args.seed, pipeline=args.pipeline)
    t_load = time.perf_counter() - t0
    pics: list[Any] = []

    def on_frame(view: Any, fe: Any) -> None:
        if not args.no_gif:
            pics.append(overlay_frame(view, fe, reference, width=args.gif_width))

    t1 = time.perf_counter()
    result = track_sequence(estimator, frames, reference, reinit_score=reinit, progress=not args.no_progress,
                            on_frame=on_frame)
    t_wall = time.perf_counter() - t1

    files = {"poses": str(write_jsonl(result, out / "poses.jsonl"))}
    if reference.pose is not None:
        from cogpose.eval.results_io import to_bop_estimates, write_results

        files["bop_csv"] = str(write_results(out / csv_name, to_bop_estimates(result, obj_id=args.obj_id)))
    if pics:
        files["gif"] = str(write_gif(pics, out / "overlay.gif", fps=args.gif_fps))
    backbone, checkpoint = _estimator_info(estimator)
    summ = result.summary()
    doc = {
        "frames_source": str(args.bop_scene or args.frames),
        "obj_id": args.obj_id,
        "reference": str(args.reference),
        "skipped_images": skipped,
        **summ,
        "wall_s": t_wall,
        "fps_wall": len(result.frames) / t_wall if t_wall > 0 else None,
        "load_model_s": t_load,
        "files": files,
        "backbone": backbone,
        "checkpoint": checkpoint,
        "device": str(device),
        "pipeline": args.pipeline,
    }
    from cogpose.io import atomic_write_bytes

    atomic_write_bytes((dumps(doc) + "\n").encode("utf-8"), out / "summary.json")
    files["summary"] = str(out / "summary.json")
    n = summ["frames"]
    per_mode = ", ".join(f"{m} {t:.3f}" for m, t in summ["seconds_per_frame_by_mode"].items())
    print(f"{n} frames in {summ['total_s']:.2f} s: {summ['fps']:.2f} frames/s (s per frame: {per_mode}; with "
          f"loading and pictures {doc['fps_wall']:.2f} frames/s)")
    print(f"re-initialised {summ['n_reinit']} (score < {reinit:g}), mean score {summ['mean_score']:.3f}, "
          f"min {summ['min_score']:.3f}")
    if "max_rotation_error_deg" in summ:
        print(f"object pose error vs GT: median {summ['median_rotation_error_deg']:.2f} deg / "
              f"{summ['median_translation_error_mm']:.1f} mm, max {summ['max_rotation_error_deg']:.2f} deg / "
              f"{summ['max_translation_error_mm']:.1f} mm")
    if skipped:
        print(f"skipped {len(skipped)} image(s) without object {args.obj_id}: {skipped}")
    if reference.pose is None:
        print("no reference_pose.json in the reference: poses are reference -> frame camera; no BOP CSV written")
    print("wrote " + ", ".join(files.values()))
    return 0
