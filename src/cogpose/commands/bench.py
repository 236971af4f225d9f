"""``cogpose bench``: several methods on the same pairs in one run, a Table-1-like markdown + CSV and a plot."""

from __future__ import annotations

import argparse
import shlex
import sys

HELP = "run several methods on the same pairs and tabulate AR, rotation errors and runtime (paper Table 1)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cogpose.commands.eval import add_common_arguments

    parser.add_argument("--methods", required=True, help="comma-separated, e.g. cog,fpfh_ransac,fpfh_ransac_icp,icp,"
                        "ppf,ppf_icp,feat_phs")  # fmt: skip
    add_common_arguments(parser)
    # in bench, --option is METHOD.KEY=VALUE (e.g. cog.refine_iters=2)


def split_options(items: list[str]) -> dict[str, dict]:
    """``["cog.refine_iters=2"]`` -> ``{"cog": {"refine_iters": 2}}``."""
    from cogpose.commands.eval import parse_options
    from cogpose.errors import InputError

    out: dict[str, dict] = {}
    for item in items:
        key = item.partition("=")[0]
        if "." not in key:
            raise InputError(f"--option {item!r}: in bench use METHOD.KEY=VALUE (e.g. cog.refine_iters=2)")
        name, _, sub = item.partition(".")
        out.setdefault(name, {}).update(parse_options([sub]))
    return out


def run(args: argparse.Namespace) -> int:
    from cogpose.eval.bench import bench_markdown, run_bench

    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    metrics = [m.strip() for m in args.metrics.split(",") if m.strip()] if args.metrics else None
    res = run_bench(
        args.dataset,
        names,
        args.out,
        pairs=args.pairs,
        limit=args.limit,
        masks=args.masks,
        checkpoint=args.checkpoint,
        split=args.split,
        metrics=metrics,
        method_options=split_options(args.option),
        progress=not args.no_progress,
        restart=args.restart,
        batch_size=args.batch_size,
        command="cogpose " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["bench"] else None,
    )
    print(bench_markdown(res))
    print("wrote " + ", ".join(str(p) for p in res.files.values()))
    return 0 if res.rows else 1
