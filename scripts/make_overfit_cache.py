"""A small view cache for the overfit diagnostic (configs/diagnostics/overfit_wide6.yaml).

Takes every cached view of a few training objects from an existing view cache (default: the wide recipe's
``data/wide/train/cache_xfeat_mnv2``, built by ``scripts/make_data.sh``) and writes them as one cache folder.
The objects are spread over the view-count ranking (every ``--stride``-th of the 40 most-seen objects), so the
subset is neither only the best- nor only the worst-covered objects.

    .venv/bin/python scripts/make_overfit_cache.py            # -> data/overfit/cache (6 objects, 361 views)
    .venv/bin/python scripts/make_overfit_cache.py --src data/overfit/cache --ids 11,13 --max-views 6 \
        --out data/overfit/tiny                                 # 2 objects x 6 views (the memorisation check)
    .venv/bin/python scripts/make_overfit_cache.py --oracle-noise 0 --out data/overfit/oracle

``--oracle-noise F`` replaces the backbone features by an oracle that no camera can give: Fourier features of each
point's GT coordinates in the object frame (``x_model = R^T (x_cam - t)`` with the view's GT pose), plus Gaussian
noise of ``F`` x the object's radius. They are the same for a surface point in every view, so with them the wide
pairs are a matter of the matching machinery alone (Sinkhorn, confidences, Umeyama, losses): the control that
says whether the network fails on wide pairs for want of view-invariant features or for another reason. (The
source's ``cache_meta.json`` is copied as it is, so the trainer reads the folder like any cache of that backbone;
never mix an oracle cache with real ones in one run.)
"""

from __future__ import annotations

import argparse
import collections
import shutil
from pathlib import Path

import torch


def oracle_features(cache: dict, noise: float, seed: int = 0) -> torch.Tensor:
    """``[V, S, D]`` float16 unit-norm Fourier features of the points' object-frame coordinates (D as the cache's).

    Coordinates are divided by each object's radius (the largest distance of its points, over all its views, from
    the object-frame origin) and get Gaussian noise of ``noise`` radii; ``D / 2`` random frequencies (~3 cycles per
    radius), sine and cosine."""
    gen = torch.Generator().manual_seed(seed)
    pose = cache["pose"].double()
    pts = cache["points"].double()
    x = torch.einsum("vji,vsj->vsi", pose[:, :3, :3], pts - pose[:, None, :3, 3])  # R^T (x - t) per view
    radius = torch.ones(len(x), dtype=torch.float64)
    for o in cache["obj_id"].unique():
        m = cache["obj_id"] == o
        radius[m] = x[m][cache["valid"][m]].norm(dim=-1).max()
    x = x / radius[:, None, None]
    x = x + noise * torch.randn(x.shape, generator=gen, dtype=torch.float64)
    D = cache["feats"].shape[-1]
    B = 3.0 * 2 * torch.pi * torch.randn(3, D // 2, generator=gen, dtype=torch.float64) / 3**0.5
    f = torch.cat([torch.sin(x @ B), torch.cos(x @ B)], -1)
    return torch.nn.functional.normalize(f, dim=-1).to(torch.float16)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", default="data/wide/train/cache_xfeat_mnv2")
    ap.add_argument("--out", default="data/overfit/cache")
    ap.add_argument("--objects", type=int, default=6)
    ap.add_argument("--stride", type=int, default=7)
    ap.add_argument("--ids", default="", help="comma-separated object ids to keep instead of the ranking pick")
    ap.add_argument("--max-views", type=int, default=0, help="at most this many views per object (0 = all)")
    ap.add_argument("--oracle-noise", type=float, default=-1.0,
                    help=">= 0: replace the features by object-frame oracle features with this noise (x radius)")
    args = ap.parse_args()
    src, out = Path(args.src), Path(args.out)
    from cogpose.data.view_cache import load_view_cache
    from cogpose.errors import InputError

    try:
        cache = load_view_cache(src)
    except InputError as exc:
        raise SystemExit(f"--src: {exc}; scripts/make_data.sh builds data/wide/train's") from exc
    obj = cache["obj_id"]
    counts = collections.Counter(obj.tolist())
    if args.ids:
        keep = [int(x) for x in args.ids.split(",")]
        missing = [o for o in keep if o not in counts]
        if missing:
            raise SystemExit(f"--ids: objects {missing} are not in {src} (it has {sorted(counts)})")
    else:
        keep = [o for o, _ in counts.most_common(40)][:: args.stride][: args.objects]
    m = torch.isin(obj, torch.tensor(keep))
    if args.max_views > 0:  # the first views of each object, in cache order
        taken: collections.Counter = collections.Counter()
        for i in m.nonzero()[:, 0].tolist():
            m[i] = taken[int(obj[i])] < args.max_views
            taken[int(obj[i])] += int(m[i])
    sub = {k: cache[k][m] for k in ("points", "valid", "feats", "pose", "obj_id")}
    sub["name"] = [n for n, b in zip(cache["name"], m.tolist()) if b]
    names = sub["name"]
    if args.oracle_noise >= 0:
        sub["feats"] = oracle_features(sub, args.oracle_noise)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(sub, out / "shard-000000.pt")
    shutil.copy(src / "cache_meta.json", out / "cache_meta.json")
    print(f"{out}: {len(names)} views of objects {keep}")


if __name__ == "__main__":
    main()
