"""Calibrate the thresholds of the ``ambiguous`` flag (:mod:`cogpose.inference.ambiguity`) on yardstick records.

    .venv/bin/python benchmarks/bench_wide.py --seed 0 --methods cog --opposite 6 --out out/wide_amb
    .venv/bin/python benchmarks/calibrate_ambiguity.py out/wide_amb/records/cog.jsonl [--max-false 0.10]

Reads per-pair records of ``bench_wide.py`` (synthetic pairs only: ids starting with ``ycbv:`` are ignored, the
real pairs are a check, not a target) with ``gt_overlap``, ``rot_err_deg`` and the flag's evidence
(``ambiguity``: ``shared``, ``colour_agreement``, ``consensus_pose``, ``runner_up``, ``rotation_deg``; records
without ``consensus_pose``, written before it existed, leave that condition open; ``rotation_deg`` is read from
``est_rotation_deg`` where the evidence lacks it), and searches a grid of the flag's thresholds
(:class:`cogpose.inference.post.PostConfig` ``amb_*``) for the one that flags the most pairs whose views share less
than 0.1 of their surface while flagging at most ``--max-false`` of the pairs the pipeline brings under 10 deg
(ties: fewer false flags). Prints the chosen thresholds, the rates, and the current defaults' rates.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np

from cogpose.errors import InputError
from cogpose.eval.runner import read_records
from cogpose.eval.wide import overlap_summary
from cogpose.inference.ambiguity import assess
from cogpose.inference.post import PostConfig

GRID = {
    "amb_min_shared": (0.3, 0.4, 0.5),
    "amb_min_colour": (-1.0, 0.0, 0.1),
    "amb_min_chroma": (-1.0, 0.0, 0.04, 0.08, 0.1, 0.12, 0.14, 0.16, 0.18, 0.2, 0.25),
    "amb_chroma_spread": (0.0, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.1),
    "amb_max_runner_up": (0.5, 0.6, 0.7, 0.8, 0.9, 9.0),
    "amb_runner_up_colour": (0.0, 0.05, 0.1, 0.15, 0.2),
    "amb_consensus_runner_up": (0.4, 0.5, 0.55, 0.6, 9.0),
    "amb_consensus_colour": (0.15, 0.2, 0.3),
    "amb_runner_up_consensus": (0.03, 0.05, 0.08, 0.1),
    "amb_close_deg": (0.0, 20.0, 30.0, 45.0, 60.0, 75.0, 90.0),
    "amb_close_consensus": (0.03, 0.05, 0.08, 0.1, 0.15),
}

#: the flag's tests (:func:`cogpose.inference.ambiguity.assess` raises the flag when any of them holds), each with
#: the thresholds it reads: the search combines every test's flags as bit sets, so a test's mask is computed once
#: per value of its own thresholds rather than once per point of the whole grid
TESTS = (
    ("amb_min_shared",),
    ("amb_min_colour",),
    ("amb_min_chroma", "amb_chroma_spread"),
    ("amb_max_runner_up", "amb_runner_up_colour"),
    ("amb_consensus_runner_up", "amb_consensus_colour", "amb_runner_up_consensus"),
    ("amb_close_deg", "amb_close_consensus"),
)


def evidence(r: dict) -> dict:
    """Record ``r``'s evidence; records written before ``rotation_deg`` was part of it carry the same angle as
    ``est_rotation_deg`` (the returned pose's relative rotation)."""
    ev = dict(r["ambiguity"])
    if ev.get("rotation_deg") is None and r.get("est_rotation_deg") is not None:
        ev["rotation_deg"] = float(r["est_rotation_deg"])
    return ev


def flag(r: dict, th: dict) -> bool:
    """The flag of record ``r`` under thresholds ``th`` (what the estimator computes from the same evidence)."""
    alts = [{"score": 1.0}] + ([{"score": r["ambiguity"]["runner_up"]}] if r["ambiguity"].get("runner_up") else [])
    return assess(evidence(r), alts, **{k[4:]: v for k, v in th.items()})[0]


def _arrays(records: list[dict]) -> dict[str, np.ndarray]:
    """The evidence of ``records`` as arrays, missing values as :func:`assess` reads them (no colour / no
    consensus: a test they would take part in is not blocked by them)."""
    evs = [evidence(r) for r in records]

    def col(key: str, missing: float) -> np.ndarray:
        return np.array([missing if ev.get(key) is None else float(ev[key]) for ev in evs])

    def col_or(ev: dict) -> float:
        v = ev.get("chroma_agreement")
        v = ev.get("colour_agreement") if v is None else v
        return -np.inf if v is None else float(v)

    return {"shared": col("shared", 1.0), "colour": col("colour_agreement", -np.inf),
            "has_colour": np.array([ev.get("colour_agreement") is not None for ev in evs]),
            "chroma": col("chroma_agreement", np.inf), "spread": col("chroma_spread", -np.inf),
            # what settles a runner-up (as assess reads it): the hues' agreement, else the colours'
            "settle": np.array([col_or(ev) for ev in evs]),
            "runner_up": col("runner_up", -np.inf), "consensus": col("consensus_pose", -np.inf),
            "has_consensus": np.array([ev.get("consensus_pose") is not None for ev in evs]),
            "rotation": col("rotation_deg", np.inf)}


def test_mask(a: dict[str, np.ndarray], th: dict) -> dict[tuple[str, ...], np.ndarray]:
    """Each of :data:`TESTS`'s masks over the records of ``a`` (:func:`_arrays`) under thresholds ``th``."""
    return {
        TESTS[0]: a["shared"] < th["amb_min_shared"],
        TESTS[1]: a["has_colour"] & (a["colour"] < th["amb_min_colour"]),
        TESTS[2]: (a["spread"] >= th["amb_chroma_spread"]) & (a["chroma"] < th["amb_min_chroma"]),
        TESTS[3]: (a["runner_up"] >= th["amb_max_runner_up"]) & (a["settle"] < th["amb_runner_up_colour"]),
        TESTS[4]: ((a["runner_up"] >= th["amb_consensus_runner_up"]) & (a["settle"] < th["amb_consensus_colour"])
                   & (a["consensus"] < th["amb_runner_up_consensus"])),
        TESTS[5]: a["has_consensus"] & (a["rotation"] < th["amb_close_deg"]) & (a["consensus"] < th["amb_close_consensus"]),
    }  # fmt: skip


def flags_fast(a: dict[str, np.ndarray], th: dict) -> np.ndarray:
    """:func:`flag` for every record at once (checked against :func:`flag` for the search's result)."""
    return np.logical_or.reduce(list(test_mask(a, th).values()))


def _bits(mask: np.ndarray) -> int:
    """A boolean mask as the bits of one integer (bit i: record i), for the search's ORs and counts."""
    return int.from_bytes(np.packbits(mask.astype(bool), bitorder="little").tobytes(), "little")


def search(low: dict[str, np.ndarray], solved: dict[str, np.ndarray], max_false: float,
           need: dict[str, np.ndarray] | None = None) -> tuple[dict, float, float] | None:
    """The thresholds of :data:`GRID` that flag the most low-overlap records (arrays ``low``) while flagging at most
    ``max_false`` of the ``solved`` ones (ties: fewer false flags; then the grid's first), every record of ``need``
    flagged: ``(thresholds, share of low flagged, share of solved flagged)``, or None when no point qualifies."""
    sets = (low, solved) + ((need,) if need is not None else ())
    options = []  # per test: [(its thresholds, (bits over low, bits over solved[, bits over need]))]
    for keys in TESTS:
        opts = []
        for values in itertools.product(*(GRID[k] for k in keys)):
            th = {k: GRID[k][0] for k in GRID} | dict(zip(keys, values))
            opts.append((dict(zip(keys, values)), tuple(_bits(test_mask(x, th)[keys]) for x in sets)))
        options.append(opts)
    n_low, n_sol = len(low["shared"]), len(solved["shared"])
    all_need = (1 << len(need["shared"])) - 1 if need is not None else 0
    limit = max_false * n_sol + 1e-9
    best: list = [None]

    def walk(i: int, acc: tuple[int, ...], chosen: dict) -> None:
        if acc[1].bit_count() > limit:  # ORs only add flags: no deeper choice brings the solved back in budget
            return
        if i == len(options):
            if need is not None and acc[2] != all_need:
                return
            key = (acc[0].bit_count(), -acc[1].bit_count())
            if best[0] is None or key > best[0][0]:
                best[0] = (key, dict(chosen))
            return
        for th, b in options[i]:
            walk(i + 1, tuple(x | y for x, y in zip(acc, b)), chosen | th)

    walk(0, (0,) * len(sets), {})
    if best[0] is None:
        return None
    (n_fl, n_fs), th = best[0]
    return {k: th[k] for k in GRID}, n_fl / max(n_low, 1), -n_fs / max(n_sol, 1)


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
    ap.add_argument("--must-flag", default=None, metavar="JSON",
                    help="a JSON list of evidence dicts (shared, colour_agreement, consensus_pose, runner_up) the "
                         "chosen thresholds must flag, e.g. the opposite-sides box of tests/test_ambiguity.py")
    args = ap.parse_args()
    try:  # a missing file: a one-line error; a torn last line (a killed bench_wide.py run) is left out
        recs = [r for r in read_records(args.records)
                if not r["id"].startswith("ycbv:") and r.get("ambiguity") and r.get("gt_overlap") is not None]
    except InputError as exc:
        raise SystemExit(str(exc)) from None
    if not recs:
        raise SystemExit(f"{args.records}: no synthetic records with gt_overlap and ambiguity evidence")
    must = []
    if args.must_flag:
        try:
            must = [{"id": f"must:{i}", "ambiguity": ev} for i, ev in enumerate(json.loads(args.must_flag))]
        except (json.JSONDecodeError, TypeError) as exc:
            raise SystemExit(f"--must-flag: expected a JSON list of evidence dicts, got {args.must_flag!r} ({exc})")
    low = _arrays([r for r in recs if r["gt_overlap"] < 0.1])
    solved = _arrays([r for r in recs if r["rot_err_deg"] < 10])
    need = _arrays(must) if must else None
    best = search(low, solved, args.max_false, need)
    if best is None:
        raise SystemExit(f"no thresholds of the grid flag at most --max-false {args.max_false} of the solved pairs"
                         + (" and every --must-flag evidence" if must else ""))
    th, fl, fs = best
    fl_slow, fs_slow = rates(recs, th)[:2]
    assert abs(fl_slow - fl) < 1e-9 and abs(fs_slow - fs) < 1e-9, "flags_fast disagrees with assess"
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
