"""``cogpose train``: train COG from BOP-webdataset shards (one process, or DDP under torchrun)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "train COG on BOP-webdataset shards (single process or DDP under torchrun); resumable"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, action="append",
                        help="YAML config (e.g. configs/train_unsupervised.yaml); repeat to merge delta configs "
                             "on top, e.g. --config configs/train_cpu_small.yaml --config configs/ablations/A1_argmax.yaml")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. train.max_steps=100 data.fraction=0.05 model.x=..")
    parser.add_argument("--run-dir", default=None, help="run folder (default: run.dir of the config)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --run-dir from its latest checkpoint (a new run if none)")
    parser.add_argument("--print-config", action="store_true", help="print the merged config and exit")
    parser.add_argument("--export", default=None, metavar="CKPT",
                        help="only export the run's latest checkpoint to the estimator format at CKPT and exit")


def run(args: argparse.Namespace) -> int:
    from cogpose.train.trainer import load_run_config, train

    cfg = load_run_config(args.config, args.overrides)
    if args.run_dir:
        cfg["run"]["dir"] = args.run_dir
    if args.print_config:
        print(json.dumps(cfg, indent=2, default=str))
        return 0
    if args.export:
        from cogpose.train.checkpoint import export_for_inference

        out = export_for_inference(Path(cfg["run"]["dir"]), args.export, inference=cfg["export"].get("inference"))
        print(f"exported {out}")
        return 0
    summary = train(cfg, cfg["run"]["dir"], resume=args.resume)
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        last = summary.get("last") or {}
        msg = f"cogpose train: step {summary['step']}/{summary['max_steps']}"
        if "loss" in last:
            msg += f", loss {last['loss']:.4f}"
        msg += f", {summary['wall_s']:.0f} s, run folder {summary['run_dir']}"
        print(msg)
        if summary.get("val"):
            from cogpose.train.validate import format_summary

            print("validation: " + format_summary(summary["val"]))
    return 3 if summary.get("interrupted") else 0
