"""``cogpose plot-training RUN_DIR [RUN_DIR ...]``: training curves of a run, or of several overlaid, as a PNG."""

from __future__ import annotations

import argparse

from cogpose.errors import InputError

HELP = "plot the loss terms, diagnostics and validation curves of a training run (or compare runs) to a PNG"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", nargs="+",
                        help="a `cogpose train` run folder (holds metrics.csv); several: their curves overlaid")
    parser.add_argument("--out", default=None,
                        help="PNG path (default RUN_DIR/training_curves.png; required when comparing runs)")
    parser.add_argument("--keys", default=None, help="comma-separated training columns to plot (default: all; "
                        "when comparing: loss, inlier_ratio, coarse/match, coarse/conf, rot_err_deg)")
    parser.add_argument("--labels", default=None, help="comma-separated legend names of the runs (comparison)")
    parser.add_argument("--smooth", type=int, default=0, help="moving-average window in steps (0 = automatic)")


def run(args: argparse.Namespace) -> int:
    from cogpose.train.plots import compare_training, plot_training

    keys = [k.strip() for k in args.keys.split(",") if k.strip()] if args.keys else None
    if len(args.run_dir) == 1:
        if args.labels:
            raise InputError("--labels: only for a comparison of several runs")
        out = plot_training(args.run_dir[0], args.out, keys=keys, smooth=args.smooth)
    else:
        if not args.out:
            raise InputError("--out: required when comparing several runs (no run folder owns the plot)")
        labels = [s.strip() for s in args.labels.split(",")] if args.labels else None
        out = compare_training(args.run_dir, args.out, keys=keys, smooth=args.smooth, labels=labels)
    print(f"wrote {out}")
    return 0
