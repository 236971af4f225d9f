"""Why the default pipeline loses the real cross-scene pairs: hypothesis generation or verification?

For each cross-scene pair of ``../shared/data/ycbv_real`` (the yardstick's 8 pairs), runs the default pipeline
and records every hypothesis it scores: how many are within ``--good`` deg of the truth (symmetry-aware), the rank
of the best such one, the verification score of the winner and of the best good one, and the score the same
verification gives the *GT pose itself* (first pass on the coarse points and second pass on all fine points),
split into its factors: geometric inlier share (``geo``), with the appearance agreement (``app``) and with the
free-space factor (``s``, the full score). If the GT pose scores below the winner, no choice among the
hypotheses can fix the pair: the score function itself prefers the wrong pose.

    .venv/bin/python benchmarks/diag_verification.py [--checkpoint cog_default] [--out out/diag_verification.json]

``--wide-misses`` asks the same of the synthetic yardstick's wide pairs (90-180 deg) that a ``bench_wide.py`` run
missed (rotation error >= 10 deg): each is estimated again with the GT pose *added to the hypotheses*; if the GT
pose (or its polish) then wins, the pair was lost by the hypotheses, else by the score. For the winner and the GT
pose the last ranking's factors on the fine points are recorded (``geo``: inlier share weighted by the
confidences; ``app``: with the appearance agreement; ``vis``: the free-space factor; ``geo_2tau``: inliers
within twice the distance):

    .venv/bin/python benchmarks/diag_verification.py --wide-misses 'out/def_s{seed}/records/cog.jsonl' \
        --seeds 0,1,2 [--option novel_views=true] --out out/diag_wide_misses.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--ycbv", default="../shared/data/ycbv_real")
    ap.add_argument("--good", type=float, default=15.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="out/diag_verification.json")
    ap.add_argument("--wide-misses", default="", help="bench_wide.py records of the default pipeline, '{seed}' in "
                    "the path: diagnose their missed 90-180 deg pairs instead (the GT pose added as a hypothesis)")
    ap.add_argument("--seeds", default="0", help="with --wide-misses: the draws (bench_wide.py --seed)")
    ap.add_argument("--shards", default="data/wide/val", help="with --wide-misses: the yardstick's views")
    ap.add_argument("--option", action="append", default=[], help="estimator option key=value (repeatable)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.wide_misses:
        wide_misses(args)
        return
    import cogpose.matching.hypotheses as H
    from cogpose.estimator import PoseEstimator
    from cogpose.eval.wide import cross_scene_pairs, symmetric_rotation_error

    score = H.score_hypotheses
    calls: list[dict] = []

    def recording(R, t, P, Q, c_p, c_q, F_p, F_q, tau, vis=None):
        s = score(R, t, P, Q, c_p, c_q, F_p, F_q, tau, vis)
        calls.append({"args": (P, Q, c_p, c_q, F_p, F_q, tau, vis), "R": R.detach().clone(), "s": s.detach().clone()})
        return s

    H.score_hypotheses = recording  # the estimator imports it at call time
    est = PoseEstimator.from_pretrained(args.checkpoint, device="cpu")
    rows = []
    for p in cross_scene_pairs(args.ycbv):
        calls.clear()
        res = est.estimate(p["query"], p["reference"])
        Tq, Tr = p["query"].pose, p["reference"].pose
        T_rq = np.linalg.inv(Tq @ np.linalg.inv(Tr))  # GT query -> reference

        def err(R_rq: np.ndarray) -> float:
            return symmetric_rotation_error(R_rq.T @ Tr[:3, :3], Tq[:3, :3], p["sym_R"])

        first = calls[0]
        e = np.array([err(R.double().numpy()) for R in first["R"]])
        s = first["s"].numpy()
        order = np.argsort(-s)
        good = e < args.good
        row = {"pair": p["label"], "gt_rotation_deg": round(p["rotation_deg"], 1), "final_err_deg": round(err(np.asarray(res.T)[:3, :3].T), 1),
               "n_hypotheses": int(len(e)), "n_good": int(good.sum()),
               "rank_of_best_good": int(np.nonzero(good[order])[0][0]) if good.any() else None,
               "winner_pass1": {"err": round(float(e[order[0]]), 1), "s": round(float(s[order[0]]), 3)}}  # fmt: skip
        if good.any():
            g = int(np.argmax(np.where(good, s, -1)))
            row["best_good_pass1"] = {"err": round(float(e[g]), 1), "s": round(float(s[g]), 3)}
        Rg = torch.tensor(T_rq[:3, :3], dtype=torch.float32)[None]
        tg = torch.tensor(T_rq[:3, 3], dtype=torch.float32)[None]
        for name, c in (("pass1", calls[0]), ("pass2", calls[1])):
            P, Q, cp, cq, Fp, Fq, tau, vis = c["args"]
            row[f"gt_{name}"] = {
                "s": round(float(score(Rg, tg, P, Q, cp, cq, Fp, Fq, tau, vis)), 3),
                "geo": round(float(score(Rg, tg, P, Q, cp, cq, None, None, tau, None)), 3),
                "app": round(float(score(Rg, tg, P, Q, cp, cq, Fp, Fq, tau, None)), 3),
                "max_s_of_hypotheses": round(float(c["s"].max()), 3),
            }
        rows.append(row)
        print(json.dumps(row))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1))
    below = sum(r["gt_pass2"]["s"] < r["gt_pass2"]["max_s_of_hypotheses"] for r in rows)
    print(f"{below} of {len(rows)} pairs: the GT pose scores below the best hypothesis (pass 2)")


def wide_misses(args: argparse.Namespace) -> None:
    """The ``--wide-misses`` diagnosis (module docstring)."""
    from cogpose.estimator import PoseEstimator
    from cogpose.eval.runner import read_records
    from cogpose.eval.wide import load_shard_views, select_binned_pairs, symmetric_rotation_error, synth_symmetries
    from cogpose.inference.post import PostProcessor
    from cogpose.matching.hypotheses import score_hypotheses

    from cogpose.commands.eval import parse_options

    est = PoseEstimator.from_pretrained(args.checkpoint, device="cpu", **parse_options(args.option))
    gt: dict[str, torch.Tensor] = {}
    last: dict = {}
    hypotheses, rank = PostProcessor.hypotheses, PostProcessor._rank

    def with_gt(self, fine, coarse, points, b, size, cache, gen, cands_R, cands_t, source, plans=True, geo=True):
        hypotheses(self, fine, coarse, points, b, size, cache, gen, cands_R, cands_t, source, plans, geo)
        if plans:  # the GT pose joins the plans' hypotheses (the first stage of the staged search)
            cands_R.append(gt["R"].to(cands_R[0])[None])
            cands_t.append(gt["t"].to(cands_t[0])[None])
            source.append("gt")

    def recording(self, Rc, tc, source, pts, tau, vis, first, cache, size, memo=None):
        out = rank(self, Rc, tc, source, pts, tau, vis, first, cache, size, memo)
        if "gt" in source:  # the factors of the winner and of the GT pose in this ranking
            w, g = int(out[0][0]), source.index("gt")
            R, t = torch.stack([Rc[w], Rc[g]]), torch.stack([tc[w], tc[g]])
            a = (pts.p, pts.q, pts.c_p, pts.c_q)
            geo = score_hypotheses(R, t, *a, None, None, tau, None)
            last.update(winner=source[w], full=score_hypotheses(R, t, *a, pts.F_p, pts.F_q, tau, vis).tolist(),
                        geo=geo.tolist(), app=score_hypotheses(R, t, *a, pts.F_p, pts.F_q, tau, None).tolist(),
                        vis=(score_hypotheses(R, t, *a, None, None, tau, vis) / geo.clamp_min(1e-9)).tolist(),
                        geo_2tau=score_hypotheses(R, t, *a, None, None, 2 * tau, None).tolist())  # fmt: skip
        return out

    PostProcessor.hypotheses, PostProcessor._rank = with_gt, recording
    views = load_shard_views([args.shards])
    syms, _, degenerate = synth_symmetries([args.shards])
    rows, seen = [], set()
    for seed in (int(s) for s in args.seeds.split(",")):
        recs = {r["id"]: r for r in read_records(args.wide_misses.format(seed=seed))}
        for s in select_binned_pairs(views, per_bin=40, seed=seed, exclude_objects=degenerate):
            q, r = views[s["query"]], views[s["reference"]]
            rec = recs.get(f"{q.name}|{r.name}")
            if rec is None or rec["bin"] not in ("90-120", "120-180") or rec["rot_err_deg"] < 10:
                continue
            if rec["id"] in seen:  # the draws share pairs
                continue
            seen.add(rec["id"])
            T_rq = np.linalg.inv(q.pose @ np.linalg.inv(r.pose))  # GT query -> reference
            gt["R"], gt["t"] = torch.from_numpy(T_rq[:3, :3].copy()).float(), torch.from_numpy(T_rq[:3, 3].copy()).float()
            last.clear()
            res = est.estimate(q, r)
            err = symmetric_rotation_error((np.asarray(res.T) @ r.pose)[:3, :3], q.pose[:3, :3],
                                           syms.get(int(q.obj_id)))  # fmt: skip
            row = {"id": rec["id"], "seed": seed, "obj_id": rec["obj_id"], "bin": rec["bin"],
                   "err_before": round(rec["rot_err_deg"], 1), "err_with_gt": round(err, 1),
                   "gt_overlap": rec.get("gt_overlap"), "hypothesis": res.extra.get("hypothesis"),
                   "gt_won": str(res.extra.get("hypothesis", "")).startswith("gt"), **last}  # fmt: skip
            rows.append(row)
            print(json.dumps(row), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1))
    lost = [r for r in rows if not r["gt_won"] and "geo" in r]
    by_geo = sum(r["geo"][1] < r["geo"][0] - 0.05 for r in lost)
    tie = [r for r in lost if abs(r["geo"][1] - r["geo"][0]) <= 0.05]
    print(f"{len(rows)} missed wide pairs: the GT pose wins {sum(r['gt_won'] for r in rows)} when added (lost by "
          f"the hypotheses); of the {len(lost)} it loses (lost by the score), its inlier share is lower by > 0.05 "
          f"in {by_geo}, within 0.05 in {len(tie)} (the appearance prefers the winner in "
          f"{sum(r['app'][1] < r['app'][0] for r in tie)}), {sum(r['gt_overlap'] < 0.3 for r in lost)} share "
          f"< 0.3 of their surface")  # fmt: skip
    inflated = [_extent_ratio(v) for v in views]
    inflated = [x for x in inflated if x is not None]
    print(f"{sum(x > 1.5 for x in inflated)} of {len(inflated)} views: the masked cloud's extent is > 1.5x that of "
          f"its points within 4x the median distance of the median (background points at the mask's border)")


def _extent_ratio(view) -> float | None:
    """The masked cloud's extent (2 x the largest distance from its centroid, as the estimator's tolerances use)
    over the same of its points within 4x the median distance from the per-axis median; None under 32 points."""
    from cogpose.geometry.pointcloud import backproject

    P, _ = backproject(np.asarray(view.depth), np.asarray(view.K), np.asarray(view.mask).astype(bool))
    if len(P) < 32:
        return None
    d = np.linalg.norm(P - np.median(P, axis=0), axis=1)
    keep = P[d < 4 * max(float(np.median(d)), 1e-6)]

    def extent(X: np.ndarray) -> float:
        return 2 * float(np.linalg.norm(X - X.mean(0), axis=1).max())

    return extent(P) / max(extent(keep), 1e-6)


if __name__ == "__main__":
    main()
