"""Diagnostic for pseudo-pose self-training (``train.pseudo_pose``, ``cogpose adapt --pseudo-pose``): how often is
the estimator's own pose right on the pairs that a label-free filter accepts?

On uniformly drawn pairs of a view cache (any two views of one object, or views at most ``--max-gap`` apart in
capture order, as ``cogpose adapt`` draws them), the estimator's post-processing on the network's plans gives a
pose and a verification score per pair, exactly as in training (cached points, no free-space test, the trainer's
``post`` settings). GT is read for this measurement only. For each filter "score >= s and estimated rotation <=
a deg" it prints the share of pairs accepted, the share of accepted pairs whose pose is right (rotation error <
10 / 30 deg), and the median GT rotation of the accepted pairs, so a threshold can be chosen before a run.

    .venv/bin/python benchmarks/diag_pseudo_pose.py --checkpoint cog_default --cache data/adapt/train/cache_xfeat_mnv2 \
        --pairs 192
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="cog_default")
    ap.add_argument("--cache", default="data/adapt/train/cache_xfeat_mnv2")
    ap.add_argument("--pairs", type=int, default=192)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-gap", type=int, default=0, help="data.cache.max_index_gap (cogpose adapt --max-gap)")
    ap.add_argument("--geo-hypotheses", type=int, default=0, help="train.pseudo_pose.geo_hypotheses")
    ap.add_argument("--scores", default="0,0.2,0.3,0.4,0.5")
    ap.add_argument("--angles", default="180,90,60,45,30")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="out/diag_pseudo_pose.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from torch.utils.data import default_collate
    from tqdm import tqdm

    from cogpose.data.view_cache import CachedPairDataset, load_view_cache
    from cogpose.estimator import PoseEstimator
    from cogpose.geometry.transforms import invert_rt, make_transform, pose_errors, rotation_error_deg
    from cogpose.train.trainer import TRAIN_DEFAULTS, cached_post_batch

    pp = TRAIN_DEFAULTS["train"]["pseudo_pose"]
    base = PoseEstimator.from_pretrained(args.checkpoint, device="cpu")
    # the trainer's pseudo-pose estimator (cogpose.train.trainer.Trainer._setup)
    est = PoseEstimator(base.model.eval(), base.backbone, device="cpu", backbone_name=base.backbone_name,
                        post={"polish": bool(pp["polish"]), "n_hypotheses": int(pp["n_hypotheses"]),
                              "geo_hypotheses": int(args.geo_hypotheses)}, seed=args.seed)  # fmt: skip
    cache = load_view_cache(args.cache)
    free = CachedPairDataset(cache, n_fine=base.n_fine, n_coarse=base.n_coarse, ignore_poses=True,
                            max_index_gap=args.max_gap)
    with_gt = CachedPairDataset(cache, n_fine=base.n_fine, n_coarse=base.n_coarse)
    rng = np.random.default_rng(args.seed)
    pairs = [free.draw(rng, 0) for _ in range(args.pairs)]
    gen = torch.Generator().manual_seed(args.seed)
    rows = []
    for b0 in tqdm(range(0, len(pairs), 8), desc="pseudo poses", unit="batch"):
        batch = default_collate(with_gt.samples(pairs[b0: b0 + 8], gen))
        with torch.no_grad():
            out = est.model(batch)
            R_rq, t_rq, score, _ = est.postprocessor.from_network(out, cached_post_batch(batch))
        R_qr, t_qr = invert_rt(R_rq, t_rq)
        err, _ = pose_errors(make_transform(R_qr.float(), t_qr.float()), batch["T_q_r"])
        eye = torch.eye(3, dtype=torch.float64).expand_as(R_qr)
        est_ang = rotation_error_deg(eye, R_qr.double())
        gt_ang = rotation_error_deg(eye, batch["T_q_r"][:, :3, :3].double())
        for i in range(len(err)):
            rows.append({"gt_deg": float(gt_ang[i]), "est_deg": float(est_ang[i]), "score": float(score[i]),
                         "err_deg": float(err[i])})
    gt = np.array([r["gt_deg"] for r in rows])
    ea = np.array([r["est_deg"] for r in rows])
    sc = np.array([r["score"] for r in rows])
    er = np.array([r["err_deg"] for r in rows])
    print(f"{len(rows)} pairs; GT rotation median {np.median(gt):.1f} deg, share < 30 / 60 deg "
          f"{(gt < 30).mean():.2f} / {(gt < 60).mean():.2f}; right (< 10 deg) over all pairs {(er < 10).mean():.2f}")
    print("| score >= | est. rotation <= | accepted | right < 10 deg | right < 30 deg | GT rotation median |")
    print("|---|---|---|---|---|---|")
    table = []
    for s in [float(x) for x in args.scores.split(",")]:
        for a in [float(x) for x in args.angles.split(",")]:
            m = (sc >= s) & (ea <= a)
            row = {"min_score": s, "max_angle": a, "accepted": float(m.mean()),
                   "right10": float((er[m] < 10).mean()) if m.any() else float("nan"),
                   "right30": float((er[m] < 30).mean()) if m.any() else float("nan"),
                   "gt_median": float(np.median(gt[m])) if m.any() else float("nan")}
            table.append(row)
            print(f"| {s:g} | {a:g} | {row['accepted']:.2f} | {row['right10']:.2f} | {row['right30']:.2f} | "
                  f"{row['gt_median']:.1f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"checkpoint": args.checkpoint, "cache": args.cache, "rows": rows,
                                          "table": table}, indent=1))


if __name__ == "__main__":
    main()
