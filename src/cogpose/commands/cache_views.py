"""``cogpose cache-views``: compute the per-view points and frozen backbone features of shard folders once."""

from __future__ import annotations

import argparse
import json

HELP = "cache the sampled points and frozen backbone features of every view of BOP-webdataset shards (fast training)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", nargs="+", help="shard folders (each gets SHARDS/cache_<backbone>/)")
    parser.add_argument("--backbone", default="xfeat_mnv2", help="backbone name (default xfeat_mnv2)")
    parser.add_argument("--n-store", type=int, default=1024, help="points stored per view (default 1024)")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    parser.add_argument("--point-descriptor", default="", metavar="PATH",
                        help="also write SHARDS/cache_<backbone>+geom/: the features with this learned point "
                             "descriptor appended (the cache of a backbone built with point_descriptor=PATH)")
    parser.add_argument("--roll", type=float, default=0.0, metavar="DEG",
                        help="describe every crop rotated by DEG about its centre (the same points; "
                             "cogpose.features.inplane): writes SHARDS/cache_<backbone>+rollDDD/, what the in-plane "
                             "rotation search trains on (data.cache.inplane)")
    parser.add_argument("--novel-pairs", type=int, default=0, metavar="N",
                        help="instead: write SHARDS/pairs_<backbone>+novel/, N training pairs whose reference is "
                             "described in a re-rendering near the query's viewpoint and whose query has its "
                             "background blacked out (what PoseEstimator(novel_views=...) gives the network; "
                             "cogpose.train.novel_pairs); needs SHARDS/cache_<backbone>/ first")
    parser.add_argument("--jitter", type=float, default=30.0, metavar="DEG",
                        help="with --novel-pairs: the rendering's viewpoint is off the GT one by up to DEG (default 30)")
    parser.add_argument("--novel-mode", choices=["jitter", "search"], default="jitter",
                        help="with --novel-pairs: the reference rendered near the GT viewpoint (jitter, default, "
                             "~0.2 s per pair) or at the candidate the estimator's search picks (search: ~2 s per "
                             "reference, --per-reference queries each); writes pairs_<backbone>+novel-search/")
    parser.add_argument("--per-reference", type=int, default=4, metavar="K",
                        help="with --novel-mode search: queries per reference (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="with --novel-pairs: the pair list and jitters")
    parser.add_argument("--finetuned", default="", metavar="PATH",
                        help="with --novel-pairs: describe both views by the backbone with these trained late layers "
                             "(build_backbone(..., finetuned=PATH), e.g. state/backbone_novel/backbone.pt); writes "
                             "pairs_<backbone>+novel+<the weights' folder name>/")
    parser.add_argument("--no-progress", action="store_true")


def novel_pairs_dir(shards: str, backbone: str, mode: str = "jitter", finetuned: str = "") -> str:
    """Where ``--novel-pairs`` writes the pair cache of a shard folder (a training source: ``data.train``); with
    ``finetuned`` weights the folder is named after theirs (``state/backbone_novel/backbone.pt`` ->
    ``pairs_xfeat_mnv2+novel+backbone_novel``), so that the frozen backbone's pairs stay beside them."""
    from pathlib import Path

    tag = f"+{Path(finetuned).resolve().parent.name}" if finetuned else ""
    return f"{str(shards).rstrip('/')}/pairs_{backbone}+novel" + ("" if mode == "jitter" else f"-{mode}") + tag


def run(args: argparse.Namespace) -> int:
    import torch

    from cogpose.data.view_cache import build_view_cache, rolled_name
    from cogpose.features.described import describe_view_cache
    from cogpose.features import build_backbone

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.finetuned and not args.novel_pairs:
        # the view cache's folder is named for its backbone alone: trained weights would overwrite the frozen one's
        raise SystemExit("cache-views: --finetuned goes with --novel-pairs only")
    opts = {"finetuned": args.finetuned} if args.finetuned else {}
    backbone = build_backbone(args.backbone, **opts).to(args.device).eval()
    name = args.backbone
    if args.roll:
        import math

        from cogpose.features.inplane import RotatedBackbone

        if args.point_descriptor:
            raise SystemExit("cache-views: --roll and --point-descriptor do not go together")
        backbone, name = RotatedBackbone(backbone, math.radians(args.roll)), rolled_name(args.backbone, args.roll)
    if args.novel_pairs:
        from pathlib import Path

        from cogpose.data.view_cache import cache_dir_for
        from cogpose.train.novel_pairs import NovelPairConfig, build_novel_pair_cache

        if args.roll or args.point_descriptor:
            raise SystemExit("cache-views: --novel-pairs goes with neither --roll nor --point-descriptor")
        config = NovelPairConfig(pairs=args.novel_pairs, jitter_deg=args.jitter, seed=args.seed, mode=args.novel_mode,
                                 per_reference=args.per_reference)  # fmt: skip
        for shards in args.shards:
            out = build_novel_pair_cache(cache_dir_for(shards, name), shards,
                                         novel_pairs_dir(shards, name, args.novel_mode, args.finetuned), backbone,
                                         name, config, progress=not args.no_progress, backbone_opts=opts)  # fmt: skip
            print(json.dumps({"shards": shards, "pairs": str(out), "files": sum(1 for _ in Path(out).glob("shard-*.pt"))}))
        return 0
    for shards in args.shards:
        out = build_view_cache(shards, backbone, name, n_store=args.n_store, image_size=args.image_size,
                               progress=not args.no_progress)
        if args.point_descriptor:
            out = describe_view_cache(out, args.point_descriptor, backbone, progress=not args.no_progress)
        n = sum(1 for _ in out.glob("shard-*.pt"))
        print(json.dumps({"shards": shards, "cache": str(out), "files": n}))
    return 0
