"""Calibrate the thresholds of the ``ambiguous`` flag (:mod:`cogpose.inference.ambiguity`) on yardstick records.

    .venv/bin/python benchmarks/bench_wide.py --seed 0 --methods cog --opposite 6 --out out/wide_amb
    .venv/bin/python benchmarks/calibrate_ambiguity.py out/wide_amb/records/cog.jsonl [--max-false 0.10]

Reads per-pair records of ``bench_wide.py`` (synthetic pairs only: ids starting with ``ycbv:`` are ignored, the
real pairs are a check, not a target) with ``gt_overlap``, ``rot_err_deg`` and the flag's evidence
(``ambiguity``: ``shared``, ``colour_agreement``, ``runner_up``), and searches a grid of the flag's thresholds
(:class:`cogpose.inference.post.PostConfig` ``amb_*``) for the one that flags the most pairs whose views share less
than 0.1 of their surface while flagging at most ``--max-false`` of the pairs the pipeline brings under 10 deg
(ties: fewer false flags). Prints the chosen thresholds, the rates, and the current defaults' rates.
"""

from __future__ import annotations

import argparse
import itertools

from cogpose.errors import InputError
from cogpose.eval.runner import read_records
from cogpose.eval.wide import overlap_summary
from cogpose.inference.ambiguity import assess
from cogpose.inference.post import PostConfig

GRID = {
    "amb_min_shared": (0.3, 0.4, 0.5, 0.6),
    "amb_min_colour": (-1.0, 0.0, 0.05, 0.1, 0.15, 0.2),
    "amb_max_runner_up": (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 9.0),
    "amb_runner_up_colour": (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 9.0),
}


def flag(r: dict, th: dict) -> bool:
    """The flag of record ``r`` under thresholds ``th`` (what the estimator computes from the same evidence)."""
    alts = [{"score": 1.0}] + ([{"score": r["ambiguity"]["runner_up"]}] if r["ambiguity"].get("runner_up") else [])
    return assess(r["ambiguity"], alts, **{k[4:]: v for k, v in th.items()})[0]


def rates(records: list[dict], th: dict) -> tuple[float, float, int, int]:
    """(share of low-overlap pairs flagged, share of solved pairs flagged, their counts) under thresholds ``th``."""
    low = [r for r in records if r["gt_overlap"] < 0.1]
    solved = [r for r in records if r["rot_err_deg"] < 10]
    fl = sum(flag(r, th) for r in low) / max(len(low), 1)
    fs = sum(flag(r, th) for r in solved) / max(len(solved), 1)
    return fl, fs, len(low), len(solved)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", nargs="+")
    ap.add_argument("--max-false", type=float, default=0.10, help="largest share of solved pairs flagged")
    ap.add_argument("--expect", default=None, metavar="LOW,SOLVED",
                    help="the defaults' stated rates (shares flagged of the low-overlap / of the solved pairs): exit 1 "
                         "when a measured one is more than --tol off (the README's numbers)")
    ap.add_argument("--tol", type=float, default=0.05)
    args = ap.parse_args()
    try:  # a missing file: a one-line error; a torn last line (a killed bench_wide.py run) is left out
        recs = [r for r in read_records(args.records)
                if not r["id"].startswith("ycbv:") and r.get("ambiguity") and r.get("gt_overlap") is not None]
    except InputError as exc:
        raise SystemExit(str(exc)) from None
    if not recs:
        raise SystemExit(f"{args.records}: no synthetic records with gt_overlap and ambiguity evidence")
    best = None
    for values in itertools.product(*GRID.values()):
        th = dict(zip(GRID, values))
        fl, fs, n_low, n_sol = rates(recs, th)
        key = (fs <= args.max_false, fl, -fs)
        if best is None or key > best[0]:
            best = (key, th, fl, fs)
    _, th, fl, fs = best
    cur = {k: getattr(PostConfig(), k) for k in GRID}
    cfl, cfs, n_low, n_sol = rates(recs, cur)
    print(f"{len(recs)} synthetic pairs: {n_low} share < 0.1 of their surface, {n_sol} under 10 deg")
    print(f"chosen (max {args.max_false:.0%} of solved pairs flagged): {th}: flags {fl:.0%} of the low-overlap pairs, "
          f"{fs:.0%} of the solved ones")
    print(f"current defaults {cur}: {cfl:.0%} / {cfs:.0%}")
    sets = {"yardstick pairs": [r for r in recs if ":" not in r["id"]],
            "opposite / near views, held-out meshes": [r for r in recs if ":" in r["id"] and "proc_" not in r["id"]],
            "opposite / near views, procedural objects": [r for r in recs if "proc_" in r["id"]]}  # fmt: skip
    print("\nwith the current defaults, by GT shared surface: pairs under 10 deg, top 1 / any of the top 3 / flagged")
    print("| pairs | shared < 0.1 | 0.1-0.3 | 0.3-0.6 | > 0.6 | flagged among pairs under 10 deg |")
    print("|---|---|---|---|---|---|")
    for name, rs in sets.items():
        rs = [{**r, "ambiguous": flag(r, cur)} for r in rs]
        rows = {x["bin"]: x for x in overlap_summary(rs)}
        cells = [f"{x['top1']} / {x['topk']} / {x['flagged']} of {x['pairs']}" if (x := rows.get(b)) else "-"
                 for b in ("0.0-0.1", "0.1-0.3", "0.3-0.6", "0.6-1.0")]  # fmt: skip
        a = rows.get("all", {"flagged_solved": 0, "solved": 0})
        print(f"| {name} | " + " | ".join(cells) + f" | {a['flagged_solved']} of {a['solved']} |")
    if args.expect:
        want = [float(x) for x in args.expect.split(",")]
        off = [(n, g, w) for n, g, w in zip(("low-overlap", "solved"), (cfl, cfs), want) if abs(g - w) > args.tol]
        for n, g, w in off:
            print(f"DRIFT: {n} pairs flagged {g:.3f}, stated {w:.3f} (tol {args.tol})")
        if off:
            raise SystemExit(1)


if __name__ == "__main__":
    main()
