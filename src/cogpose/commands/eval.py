"""``cogpose eval``: run a method on every target of a BOP dataset (single-reference protocol) and score it."""

from __future__ import annotations

import argparse

HELP = "estimate every target of a BOP dataset with one reference view each, write the BOP CSV and score it"


def parse_options(items: list[str] | None) -> dict:
    """``["refine_iters=2", "device=cpu"]`` -> ``{"refine_iters": 2, "device": "cpu"}`` (values parsed as YAML)."""
    import yaml

    from cogpose.errors import InputError

    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--option {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise InputError(f"--option {item!r}: cannot parse the value ({exc})") from exc
    return out


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by ``eval`` and ``bench``."""
    parser.add_argument("--dataset", required=True, help="BOP dataset root (e.g. ../shared/data/ycbv_real, datasets/lmo)")
    parser.add_argument("--split", default=None, help="split folder (default: test, else the first split with scenes)")
    parser.add_argument("--pairs", default=None, help="pairs JSON (cogpose make-pairs); default: the protocol's pairs "
                        "(seed 0), made once and kept in OUT/pairs.json")  # fmt: skip
    parser.add_argument("--masks", default="gt", help="query masks: 'gt' (visible GT masks), 'detect' (found in the "
                        "query image from the pair's reference alone, cogpose.detect) or a detections JSON "
                        "(BOP default CNOS / UnoSeg segmentations)  (default: %(default)s)")  # fmt: skip
    parser.add_argument("--checkpoint", default=None, help="COG checkpoint (default: the shipped one)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N pairs (whole targets)")
    parser.add_argument("--metrics", default=None, help="comma-separated vsd,mssd,mspd (default: mssd,mspd and vsd "
                        "when every target image has depth)")  # fmt: skip
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="option for the method factory, e.g. refine_iters=2 or device=cuda (repeatable)")
    parser.add_argument("--out", required=True, help="output folder (an earlier run there is resumed)")
    parser.add_argument("--restart", action="store_true", help="discard an earlier run in OUT instead of resuming it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--batch-size", type=int, default=1, help="pairs per estimate_batch call of methods that "
                        "have one (cog); the journal is still written pair by pair (default: %(default)s)")  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--method", required=True, help="cog or a baseline: fpfh_ransac, fpfh_ransac_icp, icp, ppf, "
                        "ppf_icp, feat_phs, feat_phs_dinov2")  # fmt: skip
    add_common_arguments(parser)


def print_scores(scores: dict) -> None:
    print(f"pairs: {scores['n_pairs']}  failed: {scores['n_failed']}  targets: {scores['n_targets']}")
    for m in scores["metrics"]:
        print(f"AR_{m.upper()}: {scores['AR_' + m.upper()]:.4f}")
    overall = scores["AR"] if scores.get("AR") is not None else scores.get("AR_mean_of_computed")
    print(f"AR: {overall:.4f}" + ("" if scores.get("AR") is not None else " (mean of the computed metrics)"))
    if scores.get("time_per_pair") is not None:
        print(f"time per pair: {scores['time_per_pair']:.3f} s")
    for k in ("overlap_iou", "ent", "delta_marginal"):
        if scores.get(k) is not None:
            print(f"{k}: {scores[k]:.4f}")


def run(args: argparse.Namespace) -> int:
    from cogpose.eval.runner import PER_OBJECT, SCORES, evaluate

    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics else None
    res = evaluate(
        args.dataset,
        args.method,
        args.out,
        pairs=args.pairs,
        masks=args.masks,
        checkpoint=args.checkpoint,
        limit=args.limit,
        method_options=parse_options(args.option),
        split=args.split,
        metrics=metrics,
        progress=not args.no_progress,
        restart=args.restart,
        batch_size=args.batch_size,
    )
    print_scores(res.scores)
    print(f"wrote {res.csv_path}, {res.out_dir / SCORES}, {res.out_dir / PER_OBJECT}")
    return 0
