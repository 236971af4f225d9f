"""``cogpose adapt``: label-free fine-tuning of a checkpoint on a user's unlabeled views (:mod:`cogpose.train.adapt`)."""

from __future__ import annotations

import argparse
import json

HELP = "fine-tune a checkpoint with COG's unsupervised losses on your own unlabeled RGB-D views (no poses); resumable"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, action="append", metavar="FOLDER",
                        help="unlabeled views: ROOT/<object>/<view>/ folders (rgb.png, depth.png, mask.png, camera.json), "
                             "a BOP-webdataset shard folder (poses ignored) or a view cache; repeat for several")
    parser.add_argument("--checkpoint", default=None,
                        help="checkpoint to adapt (path or shipped name; default: the shipped cog_default)")
    parser.add_argument("--run-dir", required=True, help="run folder (cache/, checkpoints/, logs, adapted.pt)")
    parser.add_argument("--val", action="append", default=[], metavar="SHARDS",
                        help="optional shard folder with GT poses, for monitoring only (validation curve)")
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps (default 300)")
    parser.add_argument("--lr", type=float, default=5e-5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    parser.add_argument("--pseudo-pose", action="store_true",
                        help="pseudo-pose self-training: the estimator's own verified poses feed the pose, match and "
                             "overlap terms (no GT either way; see cogpose.train.adapt)")
    parser.add_argument("--max-gap", type=int, default=0, metavar="K",
                        help="pair only views at most K places apart in capture order (sorted view folder names, "
                             "or the image order of shards): the frames of a video, so the pairs are near each "
                             "other without any pose known (data.cache.max_index_gap; default 0 = any two views)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="trainer config overrides, e.g. train.ckpt_every=20 (losses that need GT are refused)")


def run(args: argparse.Namespace) -> int:
    from cogpose.inference.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint, resolve_checkpoint
    from cogpose.train.adapt import adapt, adapt_config, prepare_sources

    if args.steps < 1:
        from cogpose.errors import InputError

        raise InputError(f"--steps: must be >= 1, got {args.steps}")
    ckpt_path = resolve_checkpoint(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    ckpt = load_checkpoint(ckpt_path)
    meta = dict(ckpt.get("meta") or {})

    def backbone():
        from cogpose.features import build_backbone

        return build_backbone(ckpt["backbone"], **dict(ckpt.get("backbone_opts") or {})).eval()

    caches = prepare_sources(args.data, args.run_dir, backbone, ckpt["backbone"],
                             image_size=int(meta.get("image_size", 224)), progress=not args.no_progress)
    if args.max_gap < 0:
        from cogpose.errors import InputError

        raise InputError(f"--max-gap: must be >= 0 (0 = any two views), got {args.max_gap}")
    overrides = [f"data.cache.max_index_gap={args.max_gap}"] if args.max_gap else []
    overrides += list(args.overrides)
    if args.threads:
        overrides.append(f"train.threads={args.threads}")
    if args.no_progress:
        overrides.append("train.progress=false")
    cfg = adapt_config(ckpt_path, caches, args.run_dir, val=args.val, steps=args.steps, lr=args.lr,
                       batch_size=args.batch_size, overrides=overrides, pseudo_pose=args.pseudo_pose)
    summary = adapt(cfg, resume=args.resume)
    print(json.dumps({k: summary.get(k) for k in ("step", "max_steps", "interrupted", "wall_s", "run_dir", "exported")},
                     default=str))
    return 3 if summary.get("interrupted") else 0
