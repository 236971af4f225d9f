"""Do the network's confidences mark the overlap at every rotation? Their ROC AUC against the GT overlap, per bin.

COG's confidences are the marginals of the optimal transport: a point with a partner in the other view should get
a high confidence, a point without one a low confidence. For held-out yardstick pairs (the validation views of
``bench_wide.py``, drawn per GT-rotation bin) this runs the network alone (paper pipeline) and scores, per pair and
view, how well the confidences rank the points that have a GT partner (within 5 % of the object size,
:func:`cogpose.eval.overlap.gt_overlap_masks`) above those that have none: the ROC AUC (0.5 = no better than
chance, 1 = perfect). Printed per bin, with the share of points that have a partner, for each checkpoint given.

With them, the number training must raise to work over the whole rotation range: the **match inlier ratio**, the share of
the query points with a GT partner whose plan match (argmax of the last plan) is right, both within 0.1 x the
reference cloud's extent (the trainer's ``inlier_ratio``; :func:`cogpose.eval.overlap.match_inlier_share`),
and the same for the nearest neighbours of the raw backbone features (cosine) on the same points: what the
trained layers add over the features they start from.

    .venv/bin/python benchmarks/diag_confidence_overlap.py --checkpoints cog_default,untrained --per-bin 16

Measured (2026-12-16, ``--per-bin 16 --seed 5``): the shipped model 0.94 / 0.92 / 0.84 / 0.72 / 0.59 over the
bins 0-30 / 30-60 / 60-90 / 90-120 / 120-180 deg (overlap share 0.91 / 0.90 / 0.78 / 0.72 / 0.43), the untrained
copy 0.48-0.56 everywhere: the learned overlap fades with the rotation and is near chance above 120 deg. On the 8
real cross-scene pairs of ``ycbv_real`` (48 deg apart) 0.91 (untrained 0.69).
Match inlier ratio (2026-12-16, same pairs, ``--out out/diag_confidence_overlap_inliers.json``; 512 / 128
points), plan / raw features: shipped 0.93 / 0.83, 0.87 / 0.69, 0.69 / 0.46, 0.40 / 0.35, 0.32 / 0.25 over the five
bins, ycbv 0.92 / 0.86; untrained plan 0.75, 0.58, 0.40, 0.31, 0.18, ycbv 0.82. At the default 1024 / 256 points
(``out/diag_confidence_overlap_inliers_1024.json``): shipped 0.95 / 0.85, 0.87 / 0.69, 0.70 / 0.47, 0.40 / 0.35,
0.30 / 0.26, ycbv 0.93 / 0.87; AUC 0.93 / 0.91 / 0.86 / 0.71 / 0.62. The trained layers add 0.10-0.23 over the
features up to 90 deg and only 0.04-0.07 above, where fewer than half of the matches are right.
With ``--fpfh`` (2026-12-17, ``--shards data/wide/val --ycbv ''``): FPFH nearest neighbours on the same points
0.38 / 0.41 / 0.28 / 0.33 / 0.19, below the backbone features' 0.85 / 0.69 / 0.47 / 0.35 / 0.26 in every bin.
With ``--shards data/wide/train`` / ``data/wide/train2`` (the shipped model's own training views / new views of its
training objects) the plan's inlier ratio is that of held-out objects: 0.92 / 0.81 / 0.70 / 0.39 / 0.31 and 0.86 /
0.82 / 0.75 / 0.44 / 0.34 (held out: 0.94 / 0.88 / 0.71 / 0.40 / 0.29): no overfitting (docs/tried/training.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", default="cog_default,untrained",
                    help="comma-separated shipped names or paths; 'untrained' = random weights")
    ap.add_argument("--shards", nargs="+", default=["data/wide/val"])
    ap.add_argument("--per-bin", type=int, default=16)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--ycbv", default="../shared/data/ycbv_real",
                    help="BOP folder whose cross-scene pairs are scored too, as bin 'ycbv' ('' = skip)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fpfh", action="store_true",
                    help="also the nearest neighbours of FPFH descriptors of the same points (radius 0.15 x size)")
    ap.add_argument("--out", default="out/diag_confidence_overlap.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from tqdm import tqdm

    from cogpose.estimator import PoseEstimator
    from cogpose.features.common import backbone_features
    from cogpose.eval.overlap import gt_overlap_masks, match_inlier_share, roc_auc
    from cogpose.eval.wide import cross_scene_pairs, load_shard_views, select_binned_pairs, synth_symmetries
    from cogpose.geometry.fpfh import fpfh
    from cogpose.geometry.icp import estimate_normals

    views = load_shard_views(args.shards)
    _, _, degenerate = synth_symmetries(args.shards)
    sel = select_binned_pairs(views, per_bin=args.per_bin, seed=args.seed, exclude_objects=degenerate)
    pairs = [{"query": views[s["query"]], "reference": views[s["reference"]], "bin": s["bin"]} for s in sel]
    if args.ycbv and Path(args.ycbv).is_dir():  # real pairs: the mustard bottle in two videos, ~48 deg apart
        pairs += [{"query": p["query"], "reference": p["reference"], "bin": "ycbv"}
                  for p in cross_scene_pairs(args.ycbv)]  # fmt: skip
    result = {}
    for name in [c.strip() for c in args.checkpoints.split(",") if c.strip()]:
        if name == "untrained":
            est = PoseEstimator.untrained(device="cpu", pipeline="paper")
        else:
            est = PoseEstimator.from_pretrained(name, device="cpu", pipeline="paper")
        per_bin: dict[str, list[tuple[float, float]]] = {}
        inl: dict[str, list[tuple[float, float]]] = {}
        for s in tqdm(pairs, desc=name, unit="pair", leave=False, disable=None):
            q, r = s["query"], s["reference"]
            res = est.estimate(q, r)
            pq_, pr = res.points_query, res.points_reference
            T_q_r = q.pose @ np.linalg.inv(r.pose)
            size = 2 * float(np.linalg.norm(pr - pr.mean(0), axis=1).max())
            gq, gr = gt_overlap_masks(pq_, pr, T_q_r, 0.05 * size)
            aucs = [a for a in (roc_auc(res.conf_query, gq), roc_auc(res.conf_reference, gr)) if a is not None]
            if aucs:
                per_bin.setdefault(s["bin"], []).append((float(np.mean(aucs)), float(gq.mean())))
            # the plan's argmax matches vs the raw backbone features' nearest neighbours, on the same sampled points
            plan, n_partner = match_inlier_share(pq_, pr, res.extra["matches"], T_q_r, 0.1 * size)
            sample = est.prepare(q, r)  # the points the network saw (same seed)
            with torch.inference_mode():
                f = backbone_features(est.backbone, torch.stack([sample["q_image"], sample["r_image"]]),
                                      torch.stack([sample["q_uv"], sample["r_uv"]]),
                                      torch.stack([sample["q_points"], sample["r_points"]]),
                                      torch.stack([sample["q_valid"], sample["r_valid"]]))  # fmt: skip
            vq, vr = sample["q_valid"].numpy().astype(bool), sample["r_valid"].numpy().astype(bool)
            fq = torch.nn.functional.normalize(f[0].float(), dim=-1)[torch.from_numpy(vq)]
            fr = torch.nn.functional.normalize(f[1].float(), dim=-1)[torch.from_numpy(vr)]
            if not (np.allclose(sample["q_points"].numpy()[vq], pq_) and np.allclose(sample["r_points"].numpy()[vr], pr)):
                raise SystemExit("the re-prepared sample differs from the estimator's points (seeded sampling changed?)")
            nn = (fq @ fr.T).argmax(-1).numpy()
            feat, _ = match_inlier_share(pq_, pr, np.stack([np.arange(len(nn)), nn], 1), T_q_r, 0.1 * size)
            geo = np.nan
            if args.fpfh:  # a purely geometric descriptor on the same points, for comparison
                hq, hr = (torch.nn.functional.normalize(fpfh(x, estimate_normals(x), 0.15 * size)[0], dim=-1)
                          for x in (torch.from_numpy(pq_).float()[None], torch.from_numpy(pr).float()[None]))  # fmt: skip
                nn_g = (hq @ hr.T).argmax(-1).numpy()
                geo, _ = match_inlier_share(pq_, pr, np.stack([np.arange(len(nn_g)), nn_g], 1), T_q_r, 0.1 * size)
            if n_partner:
                inl.setdefault(s["bin"], []).append((plan, feat, geo))
        result[name] = {b: {"auc": float(np.mean([v[0] for v in vals])), "overlap": float(np.mean([v[1] for v in vals])),
                            "pairs": len(vals),
                            "inlier_plan": float(np.mean([v[0] for v in inl.get(b, [(np.nan,) * 3])])),
                            "inlier_features": float(np.mean([v[1] for v in inl.get(b, [(np.nan,) * 3])])),
                            "inlier_fpfh": float(np.mean([v[2] for v in inl.get(b, [(np.nan,) * 3])]))}
                        for b, vals in per_bin.items()}  # fmt: skip
        cells = [f"{b}{'' if b == 'ycbv' else ' deg'} AUC {v['auc']:.2f} (overlap {v['overlap']:.2f}, {v['pairs']} pairs), "
                 f"inliers plan {v['inlier_plan']:.2f} / features {v['inlier_features']:.2f}"
                 + (f" / fpfh {v['inlier_fpfh']:.2f}" if args.fpfh else "")
                 for b, v in result[name].items()]  # fmt: skip
        print(f"{name}: " + "; ".join(cells), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
