"""Choose the staged search's threshold (``post.early_exit``) on yardstick records that recorded both stages.

    .venv/bin/python benchmarks/bench_wide.py --seed 1 --ycbv '' --methods "cog:post.early_exit=2" --out out/ee_s1
    .venv/bin/python benchmarks/calibrate_early_exit.py out/ee_s1/records/cog_post.early_exit=2.jsonl [--check ...]

With ``early_exit`` above 1 the estimator runs both stages and returns the one-stage answer, recording the first
stage's winner (``plan_stage``: its score and rotation error). A threshold ``th`` then ends the search exactly for the
pairs whose first-stage score is at least ``th``, and those pairs get the first stage's pose: the outcome of any
threshold is known from one run. For each threshold of a grid this prints the share of pairs that end early and,
per GT-rotation bin, the pairs under 10 deg lost and won against the one-stage answer. The chosen threshold is the
lowest one that loses at most ``--max-lost`` pairs in every bin of the calibration records (``records``); ``--check``
records (another draw) are then scored with it, never used to choose.
"""

from __future__ import annotations

import argparse

from cogpose.errors import InputError
from cogpose.eval.runner import read_records

GRID = [round(0.20 + 0.02 * i, 2) for i in range(31)]  # 0.20 .. 0.80


def load(paths: list[str]) -> list[dict]:
    """Records with a recorded first stage (synthetic pairs only: ``ycbv:`` ids are a check, not a target)."""
    try:  # a missing file: a one-line error; a torn last line (a killed bench_wide.py run) is left out
        recs = [r for r in read_records(paths) if r.get("plan_stage") and not str(r["id"]).startswith("ycbv:")]
    except InputError as exc:
        raise SystemExit(str(exc)) from None
    if not recs:
        raise SystemExit(f"{paths}: no records with 'plan_stage' (run bench_wide.py with cog:post.early_exit=2)")
    return recs


def outcome(recs: list[dict], th: float) -> dict:
    """Share ending early, and per bin the pairs under 10 deg: one-stage, with the threshold, lost, won."""
    bins: dict[str, dict[str, int]] = {}
    n_exit = 0
    for r in recs:
        b = bins.setdefault(r["bin"], {"pairs": 0, "one": 0, "staged": 0, "lost": 0, "won": 0})
        ends = r["plan_stage"]["score"] >= th
        n_exit += ends
        one = r["rot_err_deg"] < 10
        staged = (r["plan_stage"]["rot_err_deg"] if ends else r["rot_err_deg"]) < 10
        b["pairs"] += 1
        b["one"] += one
        b["staged"] += staged
        b["lost"] += one and not staged
        b["won"] += staged and not one
    return {"exit": n_exit / len(recs), "bins": bins}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", nargs="+")
    ap.add_argument("--check", nargs="*", default=[], help="records of another draw, scored with the chosen threshold")
    ap.add_argument("--max-lost", type=int, default=0, help="most pairs under 10 deg a bin may lose (per record file)")
    args = ap.parse_args()
    per_file = [load([p]) for p in args.records]
    chosen = None
    print("threshold | ends early | lost / won per bin (calibration, pooled)")
    for th in GRID:
        pooled = outcome([r for f in per_file for r in f], th)
        worst = max(b["lost"] for f in per_file for b in outcome(f, th)["bins"].values())
        cells = " ".join(f"{k}:{v['lost']}/{v['won']}" for k, v in sorted(pooled["bins"].items(), key=lambda kv: float(kv[0].split('-')[0])))
        print(f"{th:.2f} | {pooled['exit']:.2f} | {cells}")
        if chosen is None and worst <= args.max_lost:
            chosen = th
    if chosen is None:
        raise SystemExit("no threshold of the grid keeps the losses within --max-lost")
    print(f"chosen: early_exit = {chosen:.2f} (lowest with <= {args.max_lost} lost in every bin of every file)")
    for p in args.check:
        res = outcome(load([p]), chosen)
        cells = ", ".join(f"{k}: {v['one']} -> {v['staged']} of {v['pairs']}" for k, v in
                          sorted(res["bins"].items(), key=lambda kv: float(kv[0].split('-')[0])))  # fmt: skip
        print(f"check {p}: ends early {res['exit']:.2f}; under 10 deg {cells}")


if __name__ == "__main__":
    main()
