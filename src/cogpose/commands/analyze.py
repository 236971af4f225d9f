"""``cogpose analyze refinement|confidence|symmetry``: the paper's analyses as PNG plots."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "the paper's analyses as plots: AR vs refinement iterations/runtime, confidence vs NN distance, AR vs overlap"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="analysis", metavar="ANALYSIS", required=True)

    p = sub.add_parser("refinement", help="evaluate COG with t = 0,1,2,3 fine iterations; AR vs runtime (paper Fig. 'Performance vs runtime')")
    p.add_argument("--dataset", required=True, help="BOP dataset root")
    p.add_argument("--iters", default="0,1,2,3", help="refinement iteration counts (default: %(default)s)")
    p.add_argument("--method", default="cog", help="method (default: %(default)s); it must accept the option below")
    p.add_argument("--option-name", default="refine_iters", help="the method option that sets t (default: %(default)s)")
    p.add_argument("--checkpoint", default=None, help="COG checkpoint (default: the shipped one)")
    p.add_argument("--pairs", default=None, help="pairs JSON (default: the protocol's, made once in OUT/pairs.json)")
    p.add_argument("--masks", default="gt", help="'gt' or a detections JSON (default: %(default)s)")
    p.add_argument("--limit", type=int, default=None, help="only the first N pairs")
    p.add_argument("--metrics", default=None, help="comma-separated vsd,mssd,mspd (default: all that the data allow)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="further method options")
    p.add_argument("--out", required=True, help="output folder (one eval folder per t, refinement.json, refinement.png)")
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("confidence", help="predicted confidence vs nearest-neighbour geometric / semantic distance; "
                                          "with --records: share of correct poses per pose-score bin")
    p.add_argument("--runs", nargs="+", default=None, help="eval folders (with points/*.npz) or .npz files")
    p.add_argument("--records", nargs="+", default=None,
                   help="per-pair records (benchmarks/bench_wide.py OUT/records/*.jsonl): pose-score calibration")
    p.add_argument("--bins", type=int, default=10, help="confidence bins over [0, 1] (default: %(default)s)")
    p.add_argument("--out", required=True, help="PNG file (a .json with the binned numbers is written beside it)")

    p = sub.add_parser("symmetry", help="per-object AR vs mean GT overlap ratio, symmetric objects marked")
    p.add_argument("--runs", nargs="+", required=True, help="eval folders (scores.json); NAME=DIR sets the legend name")
    p.add_argument("--out", required=True, help="PNG file (a .json with the rows is written beside it)")


def run(args: argparse.Namespace) -> int:
    from cogpose.eval import analysis as A

    if args.analysis == "refinement":
        from cogpose.commands.eval import parse_options

        iters = [int(x) for x in args.iters.split(",") if x.strip()]
        metrics = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics else None
        rows = A.refinement_sweep(args.dataset, args.out, iters=iters, method=args.method, checkpoint=args.checkpoint,
                                  pairs=args.pairs, limit=args.limit, masks=args.masks, metrics=metrics,
                                  option_name=args.option_name, method_options=parse_options(args.option),
                                  progress=not args.no_progress)  # fmt: skip
        png = A.plot_refinement(rows, Path(args.out) / "refinement.png")
        for r in rows:
            tp = "-" if r["time_per_pair"] is None else f"{r['time_per_pair']:.3f} s"
            print(f"t={r['t']}: AR {100 * r['AR']:.1f}  time/pair {tp}  (pairs {r['n_pairs']}, failed {r['n_failed']})")
        print(f"wrote {png}")
        return 0
    if args.analysis == "confidence" and args.records:
        from cogpose.eval.wide import plot_score_calibration, score_calibration

        from cogpose.eval.runner import read_records

        recs = read_records(args.records)  # a missing file is an error; a torn last line (a killed run) is left out
        cal = score_calibration(recs, n_bins=args.bins)
        png = plot_score_calibration(cal, args.out)
        Path(png).with_suffix(".json").write_text(json.dumps(cal, indent=2) + "\n", encoding="utf-8")
        for a, b, n, u10, u30 in zip(cal["edges"][:-1], cal["edges"][1:], cal["count"], cal["under_10"], cal["under_30"]):
            print(f"score {a:.3f}-{b:.3f}: {n} pairs, < 10 deg {u10:.2f}, < 30 deg {u30:.2f}")
        print(f"wrote {png}")
        return 0
    if args.analysis == "confidence":
        if not args.runs:
            from cogpose.errors import InputError

            raise InputError("analyze confidence: give --runs (point confidences) or --records (pose scores)")
        stats = A.confidence_statistics(A.load_point_files(args.runs), n_bins=args.bins)
        png = A.plot_confidence(stats, args.out)
        Path(png).with_suffix(".json").write_text(json.dumps(stats, indent=2) + "\n", encoding="utf-8")
        for lo, n, g in zip(stats["edges"][:-1], stats["count"], stats["geo_mean"]):
            print(f"conf >= {lo:.2f}: {n} points, mean NN distance " + ("-" if g is None else f"{g:.2f} mm"))
        print(f"wrote {png}")
        return 0
    series = {}
    for item in args.runs:
        name, sep, d = item.partition("=")
        if not sep:
            name, d = Path(item).name, item
        series[name] = A.symmetry_rows(d)
    png = A.plot_symmetry(series, args.out)
    Path(png).with_suffix(".json").write_text(json.dumps(series, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {png}")
    return 0
