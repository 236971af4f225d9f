"""Learned descriptors against the frozen features pair by pair: pooled draws of the feature yardstick, sign test.

For the draws ``--seeds`` of ``benchmarks/bench_feature_match.py``'s pairs (24 per bin each, distinct pairs
pooled), every pair's nearest-neighbour inlier share of each candidate is compared with the frozen ``xfeat_mnv2``
features' share on the same points; printed per bin group: the mean shares, how many pairs each is better on, and
the two-sided exact sign test (:func:`cogpose.eval.wide.sign_test_p`).

    .venv/bin/python benchmarks/compare_features.py --geom state/descriptor/geom/descriptor.pt \\
        --descriptors fused_skip=state/descriptor/fused_skip/descriptor.pt
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="data/wide/val/cache_xfeat_mnv2")
    ap.add_argument("--shards", default="data/wide/val")
    ap.add_argument("--seeds", default="5,6,7")
    ap.add_argument("--per-bin", type=int, default=24)
    ap.add_argument("--geom", default="", help="a geometry-only descriptor, compared as 'geom + xfeat_mnv2'")
    ap.add_argument("--descriptors", nargs="*", default=[], help="NAME=PATH of descriptors compared as they are")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import nn_matches, select_cache_pairs
    from cogpose.eval.overlap import match_inlier_share
    from cogpose.eval.wide import sign_test_p, synth_symmetries
    from cogpose.features.point_descriptor import load_descriptor

    cache = load_view_cache(args.cache)
    degenerate = synth_symmetries([args.shards])[2]
    fns = {"xfeat_mnv2": lambda p, v, f: torch.nn.functional.normalize(f, dim=-1)}
    if args.geom:
        g = load_descriptor(args.geom)
        fns["geom + xfeat_mnv2"] = lambda p, v, f: torch.cat([g(p, v, f), torch.nn.functional.normalize(f, dim=-1)], -1)
    for item in args.descriptors:
        name, path = item.split("=", 1)
        fns[name] = lambda p, v, f, m=load_descriptor(path): m(p, v, f)
    pairs = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        for q, r, k in select_cache_pairs(cache, args.per_bin, seed=seed, exclude_objects=degenerate):
            pairs.setdefault((q, r), k)
    views = sorted({v for qr in pairs for v in qr})
    desc: dict = {}
    with torch.inference_mode():
        for s in range(0, len(views), 32):
            vs = views[s : s + 32]
            p, v, f = cache["points"][vs].float(), cache["valid"][vs], cache["feats"][vs].float()
            outs = {n: fn(p, v, f) for n, fn in fns.items()}
            for i, x in enumerate(vs):
                desc[x] = {n: o[i][v[i]] for n, o in outs.items()}
    rows = []
    for (q, r), k in pairs.items():
        vq, vr = cache["valid"][q], cache["valid"][r]
        pq, pr = cache["points"][q][vq].double().numpy(), cache["points"][r][vr].double().numpy()
        T = (cache["pose"][q] @ torch.linalg.inv(cache["pose"][r])).numpy()
        size = 2 * float(np.linalg.norm(pr - pr.mean(0), axis=1).max())
        row = {"bin": k}
        for n in fns:
            share, npart = match_inlier_share(pq, pr, nn_matches(desc[q][n], desc[r][n]), T, 0.1 * size)
            row[n] = share if npart else None
        if row["xfeat_mnv2"] is not None:
            rows.append(row)
    print(f"{len(rows)} distinct pairs (draws {args.seeds}, {args.per_bin} per bin each)")
    for label, group in (("0-90 deg", (0, 1, 2)), ("90-180 deg", (3, 4)), ("all", (0, 1, 2, 3, 4))):
        sel = [r for r in rows if r["bin"] in group]
        for n in list(fns)[1:]:
            d = np.array([r[n] - r["xfeat_mnv2"] for r in sel])
            w, lo = int((d > 0).sum()), int((d < 0).sum())
            print(f"{label:10s} {n:20s} pairs {len(sel)}: mean share xfeat_mnv2 {np.mean([r['xfeat_mnv2'] for r in sel]):.3f}"
                  f" vs {np.mean([r[n] for r in sel]):.3f}; better on {w}, worse on {lo}, sign test p {sign_test_p(w, w + lo):.2g}")


if __name__ == "__main__":
    main()
