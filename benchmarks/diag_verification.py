"""Why the default pipeline loses the real cross-scene pairs: hypothesis generation or verification?

For each cross-scene pair of ``../shared/data/ycbv_real`` (the yardstick's 8 pairs), runs the default pipeline
and records every hypothesis it scores: how many are within ``--good`` deg of the truth (symmetry-aware), the rank
of the best such one, the verification score of the winner and of the best good one, and the score the same
verification gives the *GT pose itself* (first pass on the coarse points and second pass on all fine points),
split into its factors: geometric inlier share (``geo``), with the appearance agreement (``app``) and with the
free-space factor (``s``, the full score). If the GT pose scores below the winner, no choice among the
hypotheses can fix the pair: the score function itself prefers the wrong pose.

    .venv/bin/python benchmarks/diag_verification.py [--checkpoint cog_default] [--out out/diag_verification.json]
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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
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


if __name__ == "__main__":
    main()
