"""The feature yardstick: nearest-neighbour inlier share of per-point features per GT-rotation bin.

For held-out validation objects (a view cache of ``cogpose synth`` renders, ``data/wide/val``, made by
``scripts/make_data.sh``) and, with ``--ycbv``, the real cross-scene pairs of ``ycbv_real``, each feature extractor
describes the same points of every view; a query point's cosine nearest neighbour among the reference points is
right when it lies within 0.1 x the object size of the point's GT partner (:mod:`cogpose.eval.feature_match`).
Printed per bin with the time per view (one thread) and the parameters; ``--network`` adds the shipped COG
network's plan inlier share (the trainer's ``inlier_ratio``) on the same pairs for the feature it was trained on.

Rows:
* ``xfeat_mnv2``: the default frozen backbone (cached features);
* ``fpfh``: FPFH of the points (radius 0.15 x size; :func:`cogpose.geometry.fpfh.fpfh`);
* ``oracle``: Fourier features of the GT object-frame coordinates (no camera gives them: the upper bound);
* ``--backbones [LABEL=]NAME[:KEY=VALUE,...] ...``: another image backbone of :func:`cogpose.features.build_backbone`
  with its options (e.g. ``disk``, ``tuned=xfeat_mnv2:finetuned=runs/backbone_tune/backbone.pt``), run on the
  yardstick's views only (the same points), alone and as ``LABEL + xfeat_mnv2`` (the mean of the cosines);
* ``--hues``: the points' hues (:func:`cogpose.inference.post.hue_embedding`, chromaticity as a smooth kernel; not
  learned), alone and beside ``xfeat_mnv2``;
* ``--rectified``: normal-rectified colour patches (:mod:`cogpose.features.rectified`, candidate c), with the
  same patches laid in the plane facing the camera as the control, and beside ``xfeat_mnv2``;
* ``--inplane K ...``: the frozen features with the in-plane rotation search over ``K`` rotations of the query
  crop (:class:`cogpose.features.inplane.InPlaneSearch`: per pair the rotation whose mutual nearest neighbours agree
  on one rigid motion); its time is ``K`` backbone passes of the query plus the choice;
* ``--novel-views``: the reference re-rendered at a grid of viewpoints and described there, per pair the rendering
  whose matches agree on one rigid motion (:class:`cogpose.features.novel_view.NovelViewSearch`, candidate f; both
  views' backgrounds blacked out); its time is the query's (one pass and the choice), the reference's (every
  rendering, once for all queries) in the JSON; beside it the same with each query's choice refined by a
  rendering at the chosen candidate's motion (``refine``); ``--novel-gt`` adds the reference rendered under the GT pose (the
  search's ceiling) and the masked frozen features (the control); with ``--network`` each of these rows also has
  that network's plan inlier share given the row's features (each pair as a two-view cache of its own, and the
  frozen features the same way: the row "the network's own input");
* ``NAME=PATH``: a learned :class:`~cogpose.features.point_descriptor.PointDescriptor` (``--descriptors``); a
  geometry-only one also as ``NAME + xfeat_mnv2`` (both unit vectors concatenated: the mean of the two cosines),
  and with ``--novel-views`` as ``NAME + novel views ...`` (beside the chosen rendering's features).

Times per view are one thread on this machine's shared CPU, the descriptors' without the backbone pass that their
input features cost (the ``xfeat_mnv2`` row's time).

    .venv/bin/python benchmarks/bench_feature_match.py --descriptors fused=runs/desc_fused/descriptor.pt \\
        --network cog_default --out docs/images/feature_match.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch


def oracle_cache(cache: dict) -> dict:
    """A copy of ``cache`` whose features are Fourier features of each point's GT object-frame coordinates
    (4 frequencies per axis, wavelengths 200 to 25 mm): what no camera gives, the upper bound of the yardstick."""
    T = torch.linalg.inv(cache["pose"]).float()
    x = (cache["points"].float() @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]) / 100.0
    ang = x[..., None] * (2.0 ** torch.arange(4, dtype=torch.float32) * np.pi)  # wavelengths 200 ... 25 mm
    return {**cache, "feats": torch.cat([ang.sin(), ang.cos()], -1).flatten(-2)}


def fpfh_extractor(points, valid, feats):
    from cogpose.geometry.fpfh import fpfh
    from cogpose.geometry.icp import estimate_normals

    out = []
    for i in range(points.shape[0]):
        x = points[i : i + 1].clone()
        v = valid[i : i + 1]
        c = x[v].mean(0)
        size = 2 * float((x[v] - c).norm(dim=-1).max())
        x[~v] = c  # padded points: put them at the centroid (their rows are dropped afterwards)
        out.append(fpfh(x, estimate_normals(x, v), 0.15 * size)[0])
    return torch.stack(out)


def _timed(fn, cache: dict, views: list[int]) -> float:
    """Milliseconds per view of ``fn`` on ``views`` (batches of 8), one thread."""
    t = time.perf_counter()
    with torch.inference_mode():
        for s in range(0, len(views), 8):
            vs = views[s : s + 8]
            fn(cache["points"][vs].float(), cache["valid"][vs], cache["feats"][vs].float())
    return 1000 * (time.perf_counter() - t) / len(views)


def parse_backbone_spec(spec: str) -> tuple[str, str, dict]:
    """``[LABEL=]NAME[:KEY=VALUE,...]`` -> ``(label, name, options)``; the label defaults to the spec itself."""
    from cogpose.commands.eval import parse_options
    from cogpose.errors import InputError

    eq, colon = spec.find("="), spec.find(":")
    label = spec
    if eq >= 0 and (colon < 0 or eq < colon):
        label, spec = spec[:eq], spec[eq + 1 :]
    name, _, rest = spec.partition(":")
    try:
        return label, name, parse_options([item for item in rest.split(",") if item])
    except InputError as exc:
        raise SystemExit(f"--backbones {spec}: {exc}") from exc


def _backbone_ms(name: str = "xfeat_mnv2", **opts) -> float:
    """Time per view of a backbone on a 224 x 224 crop with 1024 points (its features' cost)."""
    from cogpose.features import build_backbone

    bb = build_backbone(name, **opts)
    img = torch.randint(0, 255, (1, 224, 224, 3), dtype=torch.uint8)
    uv = torch.rand(1, 1024, 2) * 223
    with torch.inference_mode():
        bb(img, uv)
        t = time.perf_counter()
        for _ in range(5):
            bb(img, uv)
    return 1000 * (time.perf_counter() - t) / 5


def rectified_feats(cache: dict, views: dict, frame: str, radius: float = 0.06, size: int = 16,
                    xfeat: torch.nn.Module | None = None) -> torch.Tensor:
    """Patch descriptors ``[V, N, d]`` of ``cache``'s points for the views ``{cache index: RGBDView}`` (zeros for the
    other views and padded points): :func:`cogpose.features.rectified.rectified_patches` of ``radius`` x the view's
    extent, normals from the stored points (12 neighbours); described by
    :func:`~cogpose.features.rectified.patch_descriptor`, or with ``xfeat`` (an ``XFeatDense``) by XFeat's dense map
    of each patch as an image of its own, at the patch centre."""
    from cogpose.features.rectified import patch_descriptor, rectified_patches
    from cogpose.geometry.icp import estimate_normals

    def describe(patches: torch.Tensor) -> torch.Tensor:
        if xfeat is None:
            return patch_descriptor(patches)
        maps = torch.cat([xfeat(patches[i : i + 256]) for i in range(0, len(patches), 256)])  # [N, 64, S/8, S/8]
        c = maps.shape[-1] // 2
        return torch.nn.functional.normalize(maps[..., c - 1 : c + 1, c - 1 : c + 1].mean((-1, -2)), dim=-1)

    out = None
    for v, view in views.items():
        val = cache["valid"][v]
        p = cache["points"][v][val].float()
        n = estimate_normals(p[None])[0]
        extent = 2 * float((p - p.mean(0)).norm(dim=-1).max())
        with torch.inference_mode():
            d = describe(rectified_patches(view.rgb, view.K, p, n, radius * extent, size, frame))
        if out is None:
            out = torch.zeros(*cache["points"].shape[:2], d.shape[-1], dtype=cache["feats"].dtype)
        out[v, val] = d.to(out.dtype)
    return out


def rolled_caches(cache_dir: str, K: int) -> list[dict] | None:
    """The caches of the crops rotated by ``360 k / K`` deg beside ``cache_dir`` (``cogpose cache-views --roll``), or
    None when one is missing."""
    from cogpose.data.view_cache import load_view_cache, rolled_name

    base = Path(cache_dir)
    name = json.loads((base / "cache_meta.json").read_text())["backbone"]
    dirs = [base.parent / f"cache_{rolled_name(name, 360.0 * k / K)}" for k in range(1, K)]
    return [load_view_cache(d) for d in dirs] if all((d / "cache_meta.json").is_file() for d in dirs) else None


def network_plan_inliers(name: str, cache_dir: str | dict, pairs, n_fine: int = 1024, n_coarse: int = 256,
                         rolled: list[dict] | None = None, per_pair: dict | None = None) -> dict:
    """The COG network's plan inlier share per bin on the yardstick pairs (its cached inputs, as training sees);
    ``rolled`` (:func:`rolled_caches`): each query at its in-plane rotation chosen by the search, as the trainer's
    ``data.cache.inplane`` gives it; ``per_pair`` ``{(q, r): (query feats [N, D], reference feats [M, D])}``: the
    pair's features in place of the cache's (the novel views' rows)."""
    from cogpose.data.view_cache import CachedPairDataset
    from cogpose.estimator import PoseEstimator
    from cogpose.eval.feature_match import bin_label
    from cogpose.features.inplane import InPlaneSearch, choose_in_batch
    from cogpose.train.validate import match_inlier_ratio

    ds = CachedPairDataset(cache_dir, n_fine=n_fine, n_coarse=n_coarse, pairs_per_epoch=1, seed=0, rolled=rolled or [])
    search = InPlaneSearch(angles=1 + len(rolled or []))
    model = PoseEstimator.from_pretrained(name, device="cpu").model.eval()

    def samples(sel: list[tuple[int, int]]) -> list[dict]:
        if per_pair is None:
            return ds.samples(sel, torch.Generator().manual_seed(0))
        out = []
        for q, r in sel:  # a two-view cache of the pair with its own features, the same points and sampling
            c = ds.data
            two = {k: c[k][[q, r]] for k in ("points", "valid", "pose", "obj_id")}
            two["feats"] = torch.stack([f.to(c["feats"].dtype) for f in per_pair[(q, r)]])
            two["name"] = [c["name"][q], c["name"][r]]
            one = CachedPairDataset(two, n_fine=n_fine, n_coarse=n_coarse, pairs_per_epoch=1, seed=0)
            out += one.samples([(0, 1)], torch.Generator().manual_seed(0))
        return out

    res = {}
    for k in sorted({b for _, _, b in pairs}):
        sel = [(q, r) for q, r, b in pairs if b == k]
        vals = []
        for s in range(0, len(sel), 8):
            batch = torch.utils.data.default_collate(samples(sel[s : s + 8]))
            if rolled:
                choose_in_batch(batch, search)
            ext = None
            if isinstance(cache_dir, dict) and "diameter" in cache_dir:  # the objects' diameters, as the shares'
                ext = cache_dir["diameter"][[r for _, r in sel[s : s + 8]]].float()
            with torch.inference_mode():
                vals.append(match_inlier_ratio(model(batch), batch, extent=ext))
        res[bin_label(k)] = float(torch.cat(vals).mean())
    return res


def plot(rows: dict, out: Path) -> None:
    """Two panels: every feature alone, and each beside the frozen features (``X + xfeat_mnv2``); the frozen
    features (black) and the oracle (black, dashed) drawn in both, a candidate in the same colour in both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suffix = " + xfeat_mnv2"
    ref, oracle = "xfeat_mnv2 (frozen)", next((n for n in rows if n.startswith("oracle")), None)
    bases = [n for n in rows if not n.endswith(suffix) and n not in (ref, oracle)]
    order = list(range(0, 20, 2)) + list(range(1, 20, 2))  # tab20's ten dark hues first, then the light ones
    key = lambda n: n.removesuffix(suffix).removesuffix(" (frozen)")  # noqa: E731  (a row and its combination)
    colours = {key(n): plt.get_cmap("tab20")(order[k % 20]) for k, n in enumerate(bases)}
    combos = [n for n in rows if n.endswith(suffix)]
    fig, axes = plt.subplots(1, 2 if combos else 1, figsize=(13 if combos else 8, 6.4), sharey=True, squeeze=False)
    bins = [b for b in next(iter(rows.values()))["bins"] if b != "ycbv"]
    x = range(len(bins))
    for ax, names, title in zip(axes[0], [bases, combos], ["alone", "beside the frozen features (mean of the cosines)"]):
        for fixed, style in ((ref, "-"), (oracle, "--")):
            if fixed in rows:
                ax.plot(x, [rows[fixed]["bins"][b] for b in bins], style, color="black", lw=2, label=fixed)
        for n in names:
            ax.plot(x, [rows[n]["bins"][b] for b in bins], marker="o", ms=4, color=colours.get(key(n)), label=n)
        ax.set_xticks(list(x), [f"{b} deg" for b in bins])
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, frameon=False)
    axes[0][0].set_ylabel("nearest-neighbour inlier share")
    fig.suptitle("Per-point features on held-out objects, by GT rotation")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def inplane_row(K: int, cache: dict, pairs, pair_views, shards: str, real, real_pairs, xfeat_ms: float) -> dict:
    """The row of the frozen features with the in-plane rotation search over ``K`` rotations: every yardstick view
    (and real view) described at each rotation by the default backbone, on the same points."""
    from cogpose.eval.feature_match import cache_views_with, search_inlier_shares, views_cache
    from cogpose.features import build_backbone
    from cogpose.features.inplane import InPlaneSearch, RotatedBackbone

    search, base = InPlaneSearch(angles=K), build_backbone("xfeat_mnv2")
    rot = [{v: cache["feats"][v] for v in pair_views}]
    rot_real = [dict(enumerate(real[0]["feats"]))] if real is not None else None
    for theta in search.thetas[1:]:
        bb = RotatedBackbone(base, theta)
        sub, index = cache_views_with(cache, pair_views, shards, bb)
        if not torch.equal(sub["points"], cache["points"][list(index)]):
            raise SystemExit("--inplane: the views' points differ from the cache's (another sampling)")
        rot.append({v: sub["feats"][i] for v, i in index.items()})
        if real is not None:
            rot_real.append(dict(enumerate(views_cache(real_pairs, bb)[0]["feats"])))
    t0 = time.perf_counter()
    res = {k: v for k, v in search_inlier_shares(cache, pairs, rot, search).items() if "/" not in k and k != "all"}
    choice_ms = 1000 * (time.perf_counter() - t0) / len(pairs)  # the choice and the matching of one pair
    if real is not None:
        res["ycbv"] = search_inlier_shares(real[0], real[1], rot_real, search)["all"]
    return {"bins": res, "ms_per_view": K * xfeat_ms + choice_ms, "params": 0}


def with_geometry(features: dict, geometry: dict[int, torch.Tensor]) -> dict:
    """Per-pair features ``{(q, r): (query [N, D], reference [N, D])}`` with each view's geometry descriptor
    beside them, both unit vectors (the cosine becomes the mean of the two, as the ``X + xfeat_mnv2`` rows)."""
    unit = torch.nn.functional.normalize
    return {(q, r): (torch.cat([unit(fq.float(), dim=-1), geometry[q]], -1),
                     torch.cat([unit(fr.float(), dim=-1), geometry[r]], -1))
            for (q, r), (fq, fr) in features.items()}  # fmt: skip


def novel_view_rows(cache: dict, pairs, pair_views, shards: str, real, real_pairs, gt: bool,
                    network: str = "", geometry: dict | None = None, backbone: str = "xfeat_mnv2",
                    search_opts: dict | None = None) -> dict:
    """The rows of the reference's novel views (candidate f): the search, and with ``gt`` the reference rendered
    under the GT pose and the masked frozen features (the search's first candidate alone: its control); with
    ``network`` each row's ``network_plan``: that network's plan inlier share given the row's features.
    ``geometry`` ``{name: geometry-only PointDescriptor}``: each search row also with that descriptor beside the
    chosen rendering's features (``NAME + novel views...``; the descriptor is invariant to the motion, so each view's
    own points are described, once; its time per view is added). ``backbone`` ``[LABEL=]NAME[:KEY=VALUE,...]``: the
    image backbone that describes both views (the frozen ``xfeat_mnv2`` by default; e.g. the fine-tuned one), its
    label in place of ``xfeat_mnv2`` in the rows' names. ``search_opts``: :class:`NovelViewSearch` options of the
    search rows (e.g. ``{"tilts": [20, 40, 60, 80]}``; the GT-render rows keep the defaults)."""
    from cogpose.data.view_cache import ROTATION_BINS, cache_shard_views
    from cogpose.eval.feature_match import bin_label, describe_views, novel_view_inlier_shares, pair_feature_shares
    from cogpose.features import build_backbone
    from cogpose.features.novel_view import NovelViewSearch

    label, name, opts = parse_backbone_spec(backbone)
    bb, found = build_backbone(name, **opts), cache_shard_views(cache, pair_views, shards)
    real_views = None
    if real is not None:
        real_views = {2 * i + j: p[role] for i, p in enumerate(real_pairs) for j, role in enumerate(("query", "reference"))}
    so = {k: tuple(v) if isinstance(v, list) else v for k, v in (search_opts or {}).items()}
    fields = {f.name for f in dataclasses.fields(NovelViewSearch)}
    if set(so) - fields:
        raise SystemExit(f"--novel-search {sorted(set(so) - fields)}: not NovelViewSearch options ({sorted(fields)})")
    variants = [(f"{label} + novel views of the reference", NovelViewSearch(**so), False),
                (f"{label} + novel views, refined by the query's camera", NovelViewSearch(**{**so, "refine": True}), False)]
    if gt:
        variants += [(f"{label} masked (the control)", NovelViewSearch(tilts=(), rolls=1), False),
                     (f"{label} + reference rendered under the GT pose", NovelViewSearch(), True)]
    def unit_descriptions(m: torch.nn.Module, c: dict, views) -> dict[int, torch.Tensor]:
        return {v: torch.nn.functional.normalize(d.float(), dim=-1) for v, d in describe_views(m, c, views, 8).items()}

    geo, geo_real, geo_ms = {}, {}, {}
    for name, m in (geometry or {}).items():
        geo[name] = unit_descriptions(m, cache, pair_views)
        geo_ms[name] = _timed(m, cache, pair_views[:32])
        if real is not None:
            geo_real[name] = unit_descriptions(m, real[0], range(len(real[0]["points"])))
    rows = {}
    for row_label, search, gt_render in variants:
        res = novel_view_inlier_shares(cache, pairs, found, search, bb, gt_render=gt_render)
        bins = {bin_label(k): res[bin_label(k)] for k in range(len(ROTATION_BINS))}
        res_real = None
        if real is not None:
            res_real = novel_view_inlier_shares(real[0], real[1], real_views, search, bb, gt_render=gt_render)
            bins["ycbv"] = res_real["all"]
        rows[row_label] = {"bins": bins, "ms_per_view": res["ms_query"], "ms_reference": res["ms_reference"], "params": 0}
        if network:
            rows[row_label]["network_plan"] = network_plan_inliers(network, cache, pairs, per_pair=res["features"])
        for name in geo if not gt_render else ():
            shares = pair_feature_shares(cache, pairs, with_geometry(res["features"], geo[name]))
            gbins = {bin_label(k): shares[bin_label(k)] for k in range(len(ROTATION_BINS))}
            if res_real is not None:
                gbins["ycbv"] = pair_feature_shares(real[0], real[1], with_geometry(res_real["features"], geo_real[name]))["all"]
            rows[f"{name} + {row_label.removeprefix(label + ' + ')}"] = {
                "bins": gbins, "ms_per_view": res["ms_query"] + geo_ms[name], "ms_reference": res["ms_reference"],
                "params": sum(x.numel() for x in geometry[name].parameters())}  # fmt: skip
    if network:  # the frozen features the same way (each pair its own two-view cache: the same point sampling)
        own = {(q, r): (cache["feats"][q], cache["feats"][r]) for q, r, _ in pairs}
        rows["xfeat_mnv2 (frozen), the network's own input"] = {
            "bins": {**{bin_label(k): float("nan") for k in range(len(ROTATION_BINS))},
                     **({"ycbv": float("nan")} if real is not None else {})}, "ms_per_view": float("nan"),
            "params": 0, "network_plan": network_plan_inliers(network, cache, pairs, per_pair=own)}  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="data/wide/val/cache_xfeat_mnv2")
    ap.add_argument("--shards", default="data/wide/val", help="the synth folder (its shape-symmetric balls are left out)")
    ap.add_argument("--per-bin", type=int, default=24)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--descriptors", nargs="*", default=[], help="NAME=PATH of learned descriptors")
    ap.add_argument("--backbones", nargs="*", default=[], help="other image backbones, [LABEL=]NAME[:KEY=VALUE,...], e.g. disk")
    ap.add_argument("--rectified", action="store_true", help="normal-rectified patch rows (candidate c)")
    ap.add_argument("--hues", action="store_true",
                    help="rows of the points' hues (cogpose.inference.post.hue_embedding, not learned), alone and "
                         "beside the frozen features")
    ap.add_argument("--inplane", nargs="*", type=int, default=[], metavar="K",
                    help="rows of the frozen features with the in-plane rotation search over K rotations")
    ap.add_argument("--novel-views", action="store_true", help="the row of the reference's novel views (candidate f)")
    ap.add_argument("--novel-gt", action="store_true", help="with --novel-views: its GT-pose ceiling and masked control")
    ap.add_argument("--novel-backbone", default="xfeat_mnv2", metavar="[LABEL=]NAME[:KEY=VALUE,...]",
                    help="with --novel-views: the backbone that describes both views (e.g. "
                         "tuned=xfeat_mnv2:finetuned=state/backbone_tune/backbone.pt)")  # fmt: skip
    ap.add_argument("--novel-search", nargs="*", default=[], metavar="KEY=VALUE",
                    help="with --novel-views: NovelViewSearch options of the search rows, e.g. tilts=[20,40,60,80]")
    ap.add_argument("--no-baselines", action="store_true", help="only the learned descriptors")
    ap.add_argument("--ycbv", default="../shared/data/ycbv_real",
                    help="BOP folder whose cross-scene pairs are scored too, as column 'ycbv' ('' = skip)")
    ap.add_argument("--network", default="", help="checkpoint whose plan inlier share is added (xfeat_mnv2 row)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--expect", nargs="*", default=[], metavar="ROW@BIN=VALUE",
                    help="guard of a stated number, e.g. 'xfeat_mnv2 (frozen)@90-120=0.37': exit 1 when it differs by "
                         "more than --tol")  # fmt: skip
    ap.add_argument("--tol", type=float, default=0.02)
    ap.add_argument("--out", default="out/feature_match.png", help="plot; the table goes beside it as .json/.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from cogpose.commands.eval import parse_options
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import attach_diameters, feature_inlier_shares, select_cache_pairs
    from cogpose.eval.wide import synth_symmetries
    from cogpose.features.point_descriptor import load_descriptor

    cache = load_view_cache(args.cache)
    info = Path(args.shards) / "models_info.json"
    if info.is_file():  # the yardstick's size: the objects' diameters (else each cloud's robust extent)
        cache = attach_diameters(cache, info)
    else:
        print(f"{info} not found: the sizes are the reference clouds' robust extents", flush=True)
    _, _, degenerate = synth_symmetries([args.shards])
    pairs = select_cache_pairs(cache, args.per_bin, seed=args.seed, exclude_objects=degenerate)
    pair_views = sorted({v for q, r, _ in pairs for v in (q, r)})
    views = pair_views[:32]  # the timed views
    xfeat_ms = (_backbone_ms() if not args.no_baselines or args.backbones or args.rectified or args.inplane or args.hues
                else None)
    extractors: dict = {}
    if not args.no_baselines:
        extractors["xfeat_mnv2 (frozen)"] = (lambda p, v, f: f, 0, xfeat_ms)
        extractors["fpfh"] = (fpfh_extractor, 0, None)
    geometry = {}  # the geometry-only descriptors (also beside the novel views)
    for item in args.descriptors:
        name, path = item.split("=", 1)
        m = load_descriptor(path)
        extractors[name] = (lambda p, v, f, m=m: m(p, v, f), sum(x.numel() for x in m.parameters()), None)
        if m.conf["d_in"] == 0:  # a geometry-only descriptor: also beside the frozen features, equal cosine weight
            geometry[name] = m
            extractors[f"{name} + xfeat_mnv2"] = (
                lambda p, v, f, m=m: torch.cat([m(p, v, f), torch.nn.functional.normalize(f, dim=-1)], -1),
                sum(x.numel() for x in m.parameters()), None)  # fmt: skip
    real = real_pairs = None
    from cogpose.features import build_backbone

    if args.ycbv and Path(args.ycbv).is_dir():
        from cogpose.eval.feature_match import views_cache
        from cogpose.eval.wide import cross_scene_pairs

        real_pairs = cross_scene_pairs(args.ycbv)
        real = views_cache(real_pairs, build_backbone("xfeat_mnv2"))
        if (Path(args.ycbv) / "models" / "models_info.json").is_file():
            real = (attach_diameters(real[0], Path(args.ycbv) / "models" / "models_info.json"), real[1])

    def add_rows(label: str, extra: torch.Tensor, extra_real: torch.Tensor | None, ms: float,
                 beside: str | None = None) -> None:
        """Rows of another feature ``extra [V, N, d]`` of the cache's points (``extra_real``: of the real views'):
        ``label`` alone, and ``beside`` (default ``label + xfeat_mnv2``) with the frozen features (the mean of the
        two cosines)."""
        d, unit = cache["feats"].shape[-1], torch.nn.functional.normalize
        both = {**cache, "feats": torch.cat([cache["feats"], extra.to(cache["feats"].dtype)], -1)}
        both_real = None
        if real is not None and extra_real is not None:  # without the real views' feature: no ycbv column
            both_real = {**real[0], "feats": torch.cat([real[0]["feats"], extra_real.to(real[0]["feats"].dtype)], -1)}
        extractors[label] = (lambda p, v, f: f[..., d:], 0, ms, (both, both_real))
        extractors[beside or f"{label} + xfeat_mnv2"] = (
            lambda p, v, f: torch.cat([unit(f[..., :d], dim=-1), unit(f[..., d:], dim=-1)], -1), 0, ms + xfeat_ms,
            (both, both_real))  # fmt: skip

    for spec in args.backbones:  # another image backbone: its features beside the cache's, on the same points
        from cogpose.eval.feature_match import cache_views_with

        label, name, opts = parse_backbone_spec(spec)
        bb = build_backbone(name, **opts)
        sub, index = cache_views_with(cache, pair_views, args.shards, bb)
        if not torch.equal(sub["points"], cache["points"][list(index)]):
            raise SystemExit(f"--backbones {name}: the views' points differ from the cache's (another sampling)")
        extra = torch.zeros(*cache["points"].shape[:2], sub["feats"].shape[-1], dtype=cache["feats"].dtype)
        extra[list(index)] = sub["feats"].to(extra.dtype)
        extra_real = None
        if real is not None:
            rv = views_cache(real_pairs, bb)[0]
            if not torch.equal(rv["points"], real[0]["points"]):
                raise SystemExit(f"--backbones {name}: the real views' points differ from the default backbone's")
            extra_real = rv["feats"]
        add_rows(f"{label} (frozen)" if label == name else label, extra, extra_real, _backbone_ms(name, **opts),
                 beside=f"{label} + xfeat_mnv2")

    if args.rectified:
        from cogpose.data.view_cache import cache_shard_views

        found = cache_shard_views(cache, pair_views, args.shards)
        real_views = None
        if real is not None:
            real_views = {2 * i + j: p[role] for i, p in enumerate(real_pairs)
                          for j, role in enumerate(("query", "reference"))}  # fmt: skip
        xf = build_backbone("xfeat_mnv2").xfeat
        variants = [("tangent", "rectified patches", {}), ("image", "image-plane patches (control)", {}),
                    ("tangent", "rectified patches -> XFeat", {"size": 32, "radius": 0.08, "xfeat": xf}),
                    ("image", "image-plane patches -> XFeat (control)", {"size": 32, "radius": 0.08, "xfeat": xf})]
        for frame, label, kw in variants:
            t0 = time.perf_counter()
            extra = rectified_feats(cache, found, frame, **kw)
            ms = 1000 * (time.perf_counter() - t0) / len(found)
            add_rows(label, extra, None if real is None else rectified_feats(real[0], real_views, frame, **kw), ms)

    if args.hues:  # the points' chromaticity as a kernel embedding (shading-free colour), read from the shards
        from cogpose.data.view_cache import cache_shard_views
        from cogpose.eval.feature_match import cache_point_pixels
        from cogpose.inference.post import hue_embedding

        found = cache_shard_views(cache, pair_views, args.shards)
        n_store, s0 = int(cache["meta"].get("n_store", cache["points"].shape[1])), int(cache["meta"].get("seed", 0))
        t0 = time.perf_counter()
        extra = torch.zeros(*cache["points"].shape[:2], 100)
        for v, view in found.items():
            uv = torch.from_numpy(cache_point_pixels(view, str(cache["name"][v]), n_store, s0)).round().long()
            rgb = torch.from_numpy(np.asarray(view.rgb)).float()
            extra[v] = hue_embedding(rgb[uv[:, 1].clamp(0, rgb.shape[0] - 1), uv[:, 0].clamp(0, rgb.shape[1] - 1)])
        add_rows("hues", extra, None, 1000 * (time.perf_counter() - t0) / max(len(found), 1))

    def measure(fn, c: dict, real_c: dict | None) -> dict:
        res = {k: v for k, v in feature_inlier_shares(fn, c, pairs).items() if "/" not in k and k != "all"}
        if real is not None and real_c is not None:
            res["ycbv"] = feature_inlier_shares(fn, real_c, real[1])["all"]
        return res

    rows = {}
    for name, (fn, params, ms, *own) in extractors.items():
        c, real_c = own[0] if own else (cache, real[0] if real else None)
        res = measure(fn, c, real_c)
        t = ms if ms is not None else _timed(fn, cache, views)
        bins = res
        rows[name] = {"bins": bins, "ms_per_view": t, "params": params}
        print(f"{name:24s} " + " ".join(f"{b} {v:.2f}" for b, v in bins.items()) + f"  {t:.0f} ms/view  {params} params",
              flush=True)  # fmt: skip
    for K in args.inplane:
        rows[f"xfeat_mnv2 + in-plane search ({K})"] = inplane_row(K, cache, pairs, pair_views, args.shards, real,
                                                                  real_pairs, xfeat_ms)  # fmt: skip
        print(f"in-plane search ({K}) " + " ".join(f"{b} {v:.2f}" for b, v in rows[f"xfeat_mnv2 + in-plane search ({K})"]["bins"].items()))
    if args.novel_views:
        for label, row in novel_view_rows(cache, pairs, pair_views, args.shards, real, real_pairs, args.novel_gt,
                                          args.network, geometry, args.novel_backbone,
                                          parse_options(args.novel_search)).items():  # fmt: skip
            rows[label] = row
            print(f"{label} " + " ".join(f"{b} {v:.2f}" for b, v in row["bins"].items())
                  + f"  {row['ms_per_view']:.0f} ms/query view, {row.get('ms_reference', float('nan')):.0f} ms/reference"
                  + (f"  network plan {row['network_plan']}" if "network_plan" in row else ""))  # fmt: skip
    if not args.no_baselines:
        res = measure(lambda p, v, f: f, oracle_cache(cache), oracle_cache(real[0]) if real else None)
        rows["oracle (GT object coords)"] = {"bins": res,
                                             "ms_per_view": float("nan"), "params": 0}  # fmt: skip
        print("oracle (GT object coords) " + " ".join(f"{b} {x:.2f}" for b, x in rows["oracle (GT object coords)"]["bins"].items()))
    if args.network:
        plan = network_plan_inliers(args.network, cache, pairs)
        print(f"network {args.network} plan inliers: " + " ".join(f"{b} {v:.2f}" for b, v in plan.items()))
        if "xfeat_mnv2 (frozen)" in rows:
            rows["xfeat_mnv2 (frozen)"]["network_plan"] = plan
        for K in args.inplane:  # the same network with the search's queries, where the rolled caches exist
            rolled = rolled_caches(args.cache, K)
            if rolled is not None:
                plan = network_plan_inliers(args.network, cache, pairs, rolled=rolled)
                rows[f"xfeat_mnv2 + in-plane search ({K})"]["network_plan"] = plan
                print(f"network {args.network} plan inliers, in-plane search ({K}): "
                      + " ".join(f"{b} {v:.2f}" for b, v in plan.items()))  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"rows": rows, "per_bin": args.per_bin, "seed": args.seed,
                                                    "cache": args.cache, "pairs": len(pairs)}, indent=1))  # fmt: skip
    bins = list(next(iter(rows.values()))["bins"])
    lines = ["| feature | " + " | ".join(b if b == "ycbv" else f"{b} deg" for b in bins) + " | ms / view | params | network plan (wide bins) |",
             "|---|" + "---:|" * (len(bins) + 3)]
    for name, r in rows.items():
        plan = r.get("network_plan")
        lines.append(f"| {name} | " + " | ".join(f"{r['bins'].get(b, float('nan')):.2f}" for b in bins)
                     + f" | {r['ms_per_view']:.0f} | {r['params']} | "
                     + (f"{plan['90-120']:.2f} / {plan['120-180']:.2f}" if plan else "-") + " |")  # fmt: skip
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(rows, out)
    print(f"wrote {out}, {out.with_suffix('.json')}, {out.with_suffix('.md')}")
    bad = []
    for item in args.expect:
        key, want = item.rsplit("=", 1)
        row, b = key.rsplit("@", 1)
        got = rows.get(row, {}).get("bins", {}).get(b)
        if got is None:
            raise SystemExit(f"--expect {item}: no row {row!r} with bin {b!r}")
        if abs(got - float(want)) > args.tol:
            bad.append(f"{row} {b} {got:.3f} (expected {want} +- {args.tol})")
    if bad:
        raise SystemExit("drifted from the stated numbers: " + "; ".join(bad))


if __name__ == "__main__":
    main()
