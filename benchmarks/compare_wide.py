"""Two methods of the wide-baseline yardstick pair by pair, pooled over draws.

    .venv/bin/python benchmarks/compare_wide.py \\
        --a out/wide_v6/records/cog.jsonl out/wide_v6_s1/records/cog.jsonl \\
        --b out/wide_v6/records/cog_untrained.jsonl out/wide_v6u_s1/records/cog_untrained.jsonl

``--a`` / ``--b``: the per-pair records (``bench_wide.py`` writes ``OUT/records/<method>.jsonl``) of one method
each, one file per draw (``--seed N``). The draws share pairs; each pair is counted once
(:func:`cogpose.eval.wide.pool_records`), and only the pairs both methods have records of are compared. Prints,
per GT-rotation bin, the pairs, how many each method solves (rotation error under ``--threshold`` deg), how many
only one of them solves and the two-sided exact sign test's p on those (:func:`cogpose.eval.wide.paired_comparison`):
"A beats B in a bin" is evidence only where p is small. The cross-scene ``ycbv:`` records are left out unless
``--ycbv`` (they use their own threshold, 15 deg, in the yardstick). ``--expect A,B`` fails unless the pooled counts are those
(the README's and docs' stated comparisons are re-measured so).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cogpose.errors import InputError
from cogpose.eval.runner import read_records as _read_records
from cogpose.eval.wide import paired_comparison, pool_records


def read_records(path: str | Path) -> list[dict]:
    """One records file (:func:`cogpose.eval.runner.read_jsonl`: a torn last line of a killed run is ignored)."""
    try:
        return _read_records(path)
    except InputError as exc:
        raise SystemExit(str(exc)) from None


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", nargs="+", required=True, help="records of method A, one file per draw")
    ap.add_argument("--b", nargs="+", required=True, help="records of method B, one file per draw")
    ap.add_argument("--names", nargs=2, default=["A", "B"], help="the two methods' names in the table")
    ap.add_argument("--threshold", type=float, default=10.0, help="rotation error (deg) under which a pair is solved")
    ap.add_argument("--ycbv", action="store_true", help="only the cross-scene ycbv: records instead of the synthetic ones")
    ap.add_argument("--expect", default=None, metavar="A,B",
                    help="fail (exit 1) unless the pooled counts of solved pairs are these: guards a stated result")
    args = ap.parse_args(argv)

    def load(files: list[str]) -> list[dict]:
        recs = pool_records(*[read_records(f) for f in files])
        return [r for r in recs if str(r["id"]).startswith("ycbv:") == args.ycbv]

    a, b = load(args.a), load(args.b)
    rows = paired_comparison(a, b, threshold_deg=args.threshold)
    na, nb = args.names
    print(f"{na}: {len(args.a)} file(s), {len(a)} distinct pairs; {nb}: {len(args.b)} file(s), {len(b)} distinct pairs; "
          f"solved = rotation error < {args.threshold:g} deg")  # fmt: skip
    print(f"| bin | pairs | {na} | {nb} | only {na} | only {nb} | sign test p |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['bin']} | {r['pairs']} | {r['a']} | {r['b']} | {r['only_a']} | {r['only_b']} | {r['p']:.3f} |")
    if args.expect:
        try:
            want = tuple(int(v) for v in args.expect.split(","))
        except ValueError:
            raise SystemExit(f"--expect {args.expect!r}: expected two integers A,B") from None
        total = next(r for r in rows if r["bin"] == "all")
        if len(want) != 2 or (total["a"], total["b"]) != want:
            raise SystemExit(f"--expect {args.expect}: solved {total['a']},{total['b']} (the stated result drifted)")
    return rows


if __name__ == "__main__":
    main()
