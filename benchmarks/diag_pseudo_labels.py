"""Diagnostic for the unsupervised recipe: how well do the paper's pseudo confidence labels find the overlap?

For a checkpoint, on the fixed validation pairs of a view cache, per GT-rotation bin and stage (coarse / fine):
the ROC-AUC of the pseudo labels ``z = phi_cycl phi_pose phi_sem`` (Eqs. 10-11, under the *predicted* pose, as in
training) and of ``phi_pose`` alone against the GT overlap (a query / reference point whose GT-moved position has
a partner in the other cloud within ``loss.match_radius``), for several RBF scales ``alpha_g``; the same for the
Chamfer RBF under the GT pose (what a perfect pose would give) and for the network's confidences; the mean label
on overlapping / non-overlapping points. GT is read for this measurement only.

    .venv/bin/python benchmarks/diag_pseudo_labels.py --checkpoint cog_untrained --checkpoint runs/cpu_unsup \
        --cache data/wide/val/cache_xfeat_mnv2 --pairs 100
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC-AUC (Mann-Whitney U) of ``score`` for binary ``label``; NaN when one class is empty."""
    pos, neg = score[label], score[~label]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    ranks[order] = np.arange(1, len(order) + 1)
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def load(spec: str, device: torch.device):
    from cogpose.estimator import PoseEstimator

    if spec == "cog_untrained":
        est = PoseEstimator.untrained(device=device)
    elif Path(spec).is_dir():
        from cogpose.train.checkpoint import export_for_inference

        tmp = Path("out/diag_tmp") / (Path(spec).name + ".pt")
        est = PoseEstimator.from_pretrained(export_for_inference(Path(spec), tmp), device=device)
    else:
        est = PoseEstimator.from_pretrained(spec, device=device)
    return est


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", required=True)
    ap.add_argument("--cache", default="data/wide/val/cache_xfeat_mnv2")
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--alphas", default="60,240,960,3840")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="out/diag_pseudo_labels.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from cogpose.data.view_cache import ROTATION_BINS, CachedPairDataset
    from cogpose.geometry.pointcloud import pairwise_sq_dist
    from cogpose.geometry.transforms import rotation_angle_deg
    from cogpose.losses import default_loss_conf, gt_pose_normalized, stage_losses
    from torch.utils.data import default_collate as collate_pairs

    alphas = [float(a) for a in args.alphas.split(",")]
    dev = torch.device("cpu")
    results = {}
    for spec in args.checkpoint:
        est = load(spec, dev)
        model = est.model.eval()
        n_fine, n_coarse = est.n_fine, est.n_coarse
        ds = CachedPairDataset(args.cache, n_fine=n_fine, n_coarse=n_coarse, pairs_per_epoch=args.pairs, shuffle=False)
        samples = list(ds)
        acc: dict[str, dict[str, list]] = {}
        for b0 in range(0, len(samples), 8):
            batch = collate_pairs(samples[b0: b0 + 8])
            with torch.no_grad():
                out = model(batch)
            T = batch["T_q_r"]
            ang = rotation_angle_deg(T[:, :3, :3].double())
            binid = np.digitize(ang.numpy(), [hi for _, hi in ROTATION_BINS[:-1]])
            gt = gt_pose_normalized(batch, out["norm"])
            for sname, stage in (("coarse", out["coarse"]), ("fine", out["fine"][-1])):
                P, Q, vp, vq = stage["P"], stage["Q"], stage["valid_p"], stage["valid_q"]
                R_gt, t_gt = gt
                d2g = pairwise_sq_dist(P @ R_gt.transpose(-1, -2) + t_gt.unsqueeze(1), Q)
                d2g = d2g.masked_fill(~vq[:, None], 1e4).masked_fill(~vp[:, :, None], 1e4)
                r2 = float(default_loss_conf["match_radius"]) ** 2
                y = torch.cat([d2g.min(-1).values < r2, d2g.min(-2).values < r2], 1)
                valid = torch.cat([vp, vq], 1)
                P_pred = P @ stage["R"].transpose(-1, -2) + stage["t"].unsqueeze(1)
                d2p = pairwise_sq_dist(P_pred, Q).masked_fill(~vq[:, None], 1e4).masked_fill(~vp[:, :, None], 1e4)
                dmin_pred = torch.cat([d2p.min(-1).values, d2p.min(-2).values], 1)
                dmin_gt = torch.cat([d2g.min(-1).values, d2g.min(-2).values], 1)
                conf = torch.cat([stage["c_p"], stage["c_q"]], 1)
                scores = {"confidence": conf}
                for a in alphas:
                    _, kern = stage_losses(stage, {**default_loss_conf, "alpha_g": a})
                    scores[f"z@{a:g}"] = torch.cat([kern["z_p"], kern["z_q"]], 1)
                    scores[f"phi_pose@{a:g}"] = torch.exp(-a * dmin_pred)
                scores["phi_pose_gt@960"] = torch.exp(-960 * dmin_gt)
                for i in range(P.shape[0]):
                    key = f"{sname} {ROTATION_BINS[binid[i]][0]:g}-{ROTATION_BINS[binid[i]][1]:.0f}"
                    d = acc.setdefault(key, {"y": []})
                    m = valid[i]
                    d["y"].append(y[i][m].numpy())
                    for k, v in scores.items():
                        d.setdefault(k, []).append(v[i][m].float().numpy())
        res = {}
        for key, d in sorted(acc.items()):
            yy = np.concatenate(d["y"])
            row = {"n_points": int(len(yy)), "overlap_share": float(yy.mean())}
            for k, v in d.items():
                if k == "y":
                    continue
                s = np.concatenate(v)
                row[f"auc {k}"] = round(auc(s, yy), 3)
                if k.startswith("z@") or k == "confidence":
                    row[f"mean {k} on/off"] = [round(float(s[yy].mean()), 3) if yy.any() else None,
                                               round(float(s[~yy].mean()), 3) if (~yy).any() else None]
            res[key] = row
        results[spec] = res
        print(f"== {spec}")
        for key, row in res.items():
            print(key, json.dumps(row))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
