"""How well does a checkpoint fit the pairs of a view cache, per GT-rotation bin? (the network alone)

For a view cache (e.g. the training objects' cache, or the overfit subsets of ``scripts/make_overfit_cache.py``)
this draws ``--per-bin`` fixed pairs of every GT-rotation bin (0-30 / 30-60 / 60-90 / 90-120 / 120-180 deg) and
runs the network on them exactly as training does (the cached points and features, ``n_fine`` / ``n_coarse``
points), printing per bin the plan's match inlier ratio (the trainer's ``inlier_ratio``: share of the query points
with a GT partner whose argmax match lands within 0.1 x the object extent of it) and the share of network poses
under 10 deg. Used for the underfitting diagnosis (docs/tried/training.md).

    .venv/bin/python benchmarks/diag_fit_bins.py --cache data/overfit/cache --checkpoints cog_default,runs/X/export.pt

Measured (2026-12-17, 32 pairs per bin, 512 / 128 points; docs/TRAINING.md "Underfitting, not overfitting"): on the
six objects of ``data/overfit/cache`` the shipped checkpoint's plan inliers 0.57 / 0.62 / 0.44 / 0.19 / 0.21, a
network trained on those objects only (runs/cap_small, 1433 steps) 0.59 / 0.56 / 0.40 / 0.23 / 0.21; with oracle
object-frame features (``data/overfit/oracle``, runs/cap_small_oracle, 443 steps) 0.88 / 0.93 / 0.89 / 0.69 / 0.81.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", nargs="+", required=True, help="view cache folder(s) (with cache_meta.json)")
    ap.add_argument("--checkpoints", default="cog_default", help="comma-separated shipped names or paths")
    ap.add_argument("--per-bin", type=int, default=32)
    ap.add_argument("--points", default="512,128", help="n_fine,n_coarse")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from cogpose.data.view_cache import ROTATION_BINS, CachedPairDataset
    from cogpose.estimator import PoseEstimator
    from cogpose.geometry.transforms import rotation_error_deg
    from cogpose.train.validate import match_inlier_ratio

    n_fine, n_coarse = (int(x) for x in args.points.split(","))
    ds = CachedPairDataset(args.cache, n_fine=n_fine, n_coarse=n_coarse, pairs_per_epoch=1, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    bins = [f"{lo:.0f}-{hi:.0f}" for lo, hi in ROTATION_BINS]  # the bins of ds.by_obj_bin's lists
    chosen: dict[str, list[tuple[int, int]]] = {}
    for k, name in enumerate(bins):
        pool = [tuple(int(v) for v in p) for lists in ds.by_obj_bin.values() for p in lists[k]]
        if pool:
            idx = rng.choice(len(pool), size=min(args.per_bin, len(pool)), replace=False)
            chosen[name] = [pool[i] for i in idx]
    result: dict = {}
    for name in [c.strip() for c in args.checkpoints.split(",") if c.strip()]:
        model = PoseEstimator.from_pretrained(name, device="cpu").model.eval()
        row = {}
        for b, pairs in chosen.items():
            gen = torch.Generator().manual_seed(args.seed)
            batch = torch.utils.data.default_collate(ds.samples(pairs, gen))
            with torch.inference_mode():
                out = model(batch)
                inl = match_inlier_ratio(out, batch)
                R = out["R"].double()  # query -> reference; GT: inverse of T_q_r
                R_gt = batch["T_q_r"][:, :3, :3].double().transpose(-1, -2)
                err = rotation_error_deg(R, R_gt)
            row[b] = {"pairs": len(pairs), "inlier_ratio": float(inl.mean()),
                      "under_10deg": float((err < 10).double().mean())}
        result[name] = row
        print(name + ": " + "; ".join(f"{b} deg inliers {v['inlier_ratio']:.2f}, <10 deg {v['under_10deg']:.2f}"
                                      for b, v in row.items()), flush=True)  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
