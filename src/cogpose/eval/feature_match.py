"""The feature yardstick: how often a per-point feature's nearest neighbour lands on the right surface point.

For a pair of views of one object with a known relative pose, a query point *has a partner* when, moved by the GT
into the reference camera, it lies within ``0.1 x`` the object's size of some reference point; its feature match
(the cosine nearest neighbour among the reference points) is *right* when the matched point lies within the same
distance of it (:func:`cogpose.eval.overlap.match_inlier_share`, the trainer's ``inlier_ratio``). The share of
right matches among the points with a partner, averaged over pairs, per GT-rotation bin
(:data:`cogpose.data.view_cache.ROTATION_BINS`), is the number a matcher built on the feature can at best start
from. Size = the object's diameter (its model's, ``models_info.json``, attached to the cache with
:func:`attach_diameters`); without one, the reference cloud's :func:`cogpose.geometry.pointcloud.robust_extent`.
(Before 2026-12-25 it was twice the largest distance of a reference point from the cloud's centroid, which the
masks' errors inflate: 1.5x the diameter on 30 % of the synthetic validation views, 4.6x on 10 %; docs/FEATURES.md,
"The yardstick's size".)

Everything here works on view caches (``cogpose cache-views``: points + frozen backbone features of each view),
so any extractor that maps ``(points, valid, feats)`` to descriptors is measured on exactly the same points.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch

from cogpose.data.view_cache import ROTATION_BINS, cache_shard_views
from cogpose.errors import InputError

__all__ = ["Extractor", "attach_diameters", "bin_label", "views_cache", "pair_angles_deg", "select_cache_pairs", "nn_matches", "feature_inlier_shares",
           "search_inlier_shares"]

#: ``(points [B, N, 3] mm, valid [B, N] bool, feats [B, N, D]) -> descriptors [B, N, d]`` (any d)
Extractor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def bin_label(k: int) -> str:
    """``"0-30"``, ..., ``"120-180"`` for bin ``k`` of ``ROTATION_BINS`` (the pose yardstick's labels)."""
    from cogpose.eval.wide import bin_label as label_of

    return label_of(ROTATION_BINS[k])


def views_cache(pairs: Sequence[dict], backbone: torch.nn.Module, n_store: int = 1024, seed: int = 0) -> tuple[dict, list]:
    """A view cache (as ``cogpose cache-views`` writes it) of the views of pose-yardstick pairs
    (``[{"query": view, "reference": view, "bin": label}]``, e.g. :func:`cogpose.eval.wide.cross_scene_pairs`) and
    their pairs ``(query index, reference index, bin index)``: the feature yardstick on real views."""
    from cogpose.data.view_cache import view_records

    labels = [bin_label(k) for k in range(len(ROTATION_BINS))]
    items, out_pairs = [], []
    for i, p in enumerate(pairs):
        for role in ("query", "reference"):
            v = p[role]
            items.append((v, np.asarray(v.pose, dtype=np.float64), int(p.get("obj_id", 0)), f"pair{i:04d}_{role}/0"))
        out_pairs.append((2 * i, 2 * i + 1, labels.index(p["bin"])))
    cache = view_records(items, backbone, n_store=n_store, seed=seed)
    return cache, out_pairs


def cache_views_with(cache: dict, views: Sequence[int], shards: str | Path,
                     backbone: torch.nn.Module) -> tuple[dict, dict[int, int]]:
    """The views ``views`` of ``cache`` (:func:`cache_shard_views`) described anew by ``backbone``: a view cache of
    those views (the same points: the cache's sampling, from its ``meta``, is seeded by the view's name) and the map
    from ``cache`` index to its index there. For image backbones that have no cache of their own: only the
    yardstick's views are run."""
    from cogpose.data.view_cache import view_records

    found = cache_shard_views(cache, views, shards)
    index = {v: i for i, v in enumerate(found)}
    items = [(w, np.asarray(w.pose, dtype=np.float64), int(w.obj_id), w.name) for w in found.values()]
    meta = cache.get("meta", {})
    rec = view_records(items, backbone, n_store=int(meta.get("n_store", cache["points"].shape[1])),
                       image_size=int(meta.get("image_size", 224)), seed=int(meta.get("seed", 0)))  # fmt: skip
    return rec, index


def attach_diameters(cache: dict, models_info: str | Path | dict) -> dict:
    """``cache`` with ``diameter [V]`` (mm, float64): each view's object's diameter from ``models_info`` (a BOP
    ``models_info.json``, or its content: ``{"<obj_id>": {"diameter": mm, ...}}``) by the cache's ``obj_id``; the
    feature yardstick's size (:func:`feature_inlier_shares`). An object missing there is an :class:`InputError`."""
    import json

    info = json.loads(Path(models_info).read_text()) if isinstance(models_info, (str, Path)) else models_info
    ids = [int(i) for i in torch.as_tensor(cache["obj_id"]).tolist()]
    missing = sorted({i for i in ids if str(i) not in info})
    if missing:
        raise InputError(f"models_info: no diameter for objects {missing[:10]} of the cache")
    return {**cache, "diameter": torch.tensor([float(info[str(i)]["diameter"]) for i in ids], dtype=torch.float64)}


def pair_angles_deg(pose: torch.Tensor, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """GT relative rotation angle (deg) of view pairs ``(a[i], b[i])`` from camera poses ``pose [V, 4, 4]``."""
    R = pose[:, :3, :3].double().numpy()
    tr = np.einsum("nij,nij->n", R[a], R[b])
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))


def select_cache_pairs(
    cache: dict, per_bin: int, seed: int = 0, exclude_objects: Iterable[int] = (), min_valid: int = 64,
    targets_only: bool = True,
) -> list[tuple[int, int, int]]:
    """Up to ``per_bin`` pairs ``(query view, reference view, bin)`` per GT-rotation bin, drawn with ``seed`` from
    the pairs of views of one object (objects in ``exclude_objects`` left out, e.g. shape-degenerate ones whose GT
    correspondences are ambiguous). ``targets_only``: only each image's target instance (cache names ending in
    ``/0``, the instance ``cogpose synth`` frames; the pose yardstick's views, :func:`cogpose.eval.wide.load_shard_views`),
    not the other, often occluded, objects of the scene. Deterministic for a cache and a seed."""
    if per_bin < 1:
        raise InputError(f"per_bin: must be >= 1, got {per_bin}")
    obj = cache["obj_id"].numpy()
    ok = cache["valid"].sum(1).numpy() >= min_valid
    if targets_only:
        ok &= np.array([str(n).endswith("/0") for n in cache["name"]])
    excl = set(int(o) for o in exclude_objects)
    cand: list[list[tuple[int, int]]] = [[] for _ in ROTATION_BINS]
    for o in np.unique(obj):
        if int(o) in excl:
            continue
        idx = np.nonzero((obj == o) & ok)[0]
        if len(idx) < 2:
            continue
        a, b = np.triu_indices(len(idx), 1)
        ang = pair_angles_deg(cache["pose"], idx[a], idx[b])
        for k, (lo, hi) in enumerate(ROTATION_BINS):
            sel = (ang >= lo) & (ang < hi)
            cand[k].extend(zip(idx[a[sel]].tolist(), idx[b[sel]].tolist()))
    rng = np.random.default_rng(seed)
    out = []
    for k, lst in enumerate(cand):
        take = rng.permutation(len(lst))[:per_bin]
        for i in take:
            q, r = lst[int(i)]
            out.append((q, r, k) if rng.random() < 0.5 else (r, q, k))
    return out


def nn_matches(desc_q: torch.Tensor, desc_r: torch.Tensor) -> np.ndarray:
    """Cosine nearest neighbours ``[N, 2]`` (query index, reference index) of ``desc_q [N, d]`` in ``desc_r [M, d]``."""
    fq = torch.nn.functional.normalize(desc_q.float(), dim=-1)
    fr = torch.nn.functional.normalize(desc_r.float(), dim=-1)
    nn = (fq @ fr.T).argmax(-1).numpy()
    return np.stack([np.arange(len(nn)), nn], 1)


def describe_views(extractor: Extractor, cache: dict, views: Sequence[int], batch_views: int = 32) -> dict[int, torch.Tensor]:
    """``{view: [N, d]}``: ``extractor``'s description of every stored point of ``cache``'s ``views`` (padded ones
    included, marked invalid to it), in batches of ``batch_views`` views."""
    desc: dict[int, torch.Tensor] = {}
    views = list(views)
    with torch.inference_mode():
        for s in range(0, len(views), batch_views):
            vs = views[s : s + batch_views]
            out = extractor(cache["points"][vs].float(), cache["valid"][vs], cache["feats"][vs].float())
            desc.update({v: out[i].cpu() for i, v in enumerate(vs)})
    return desc


def feature_inlier_shares(
    extractor: Extractor,
    cache: dict,
    pairs: Sequence[tuple[int, int, int]],
    threshold: float = 0.1,
    batch_views: int = 32,
) -> dict[str, float | int]:
    """Mean nearest-neighbour inlier share per bin of ``extractor`` on ``pairs`` (:func:`select_cache_pairs`) of
    ``cache``; returns ``{bin label: share, bin label + "/pairs": n}`` and the same over all pairs as ``"all"``. The extractor sees each view once, in
    batches of ``batch_views`` views (:func:`describe_views`)."""
    desc = describe_views(extractor, cache, sorted({v for q, r, _ in pairs for v in (q, r)}), batch_views)
    return pair_feature_shares(cache, pairs, {(q, r): (desc[q], desc[r]) for q, r, _ in pairs}, threshold)


def _bin_shares(cache: dict, pairs: Sequence[tuple[int, int, int]], describe: Callable, threshold: float) -> dict:
    """Mean nearest-neighbour inlier share per bin; ``describe(q, r)`` -> the two views' descriptors of their valid
    points ``([Nq, d], [Nr, d])``."""
    from cogpose.eval.overlap import match_inlier_share
    from cogpose.geometry.pointcloud import robust_extent

    shares: dict[int, list[float]] = {}
    for q, r, k in pairs:
        vq, vr = cache["valid"][q], cache["valid"][r]
        pq, pr = cache["points"][q][vq].double().numpy(), cache["points"][r][vr].double().numpy()
        T = (cache["pose"][q] @ torch.linalg.inv(cache["pose"][r])).numpy()
        size = float(cache["diameter"][r]) if "diameter" in cache else robust_extent(pr)
        share, n = match_inlier_share(pq, pr, nn_matches(*describe(q, r)), T, threshold * size)
        if n:
            shares.setdefault(k, []).append(share)
    res: dict[str, float | int] = {}
    every = [x for v in shares.values() for x in v]
    res["all"], res["all/pairs"] = (float(np.mean(every)) if every else float("nan")), len(every)
    for k in range(len(ROTATION_BINS)):
        v = shares.get(k, [])
        res[bin_label(k)] = float(np.mean(v)) if v else float("nan")
        res[bin_label(k) + "/pairs"] = len(v)
    return res


def pair_feature_shares(cache: dict, pairs: Sequence[tuple[int, int, int]],
                        features: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]],
                        threshold: float = 0.1) -> dict[str, float | int]:
    """:func:`feature_inlier_shares` of features given per pair: ``features[(q, r)] = (query [N, D], reference
    [N, D])`` over all the cache's stored points of the two views (as its ``feats``; the valid ones are matched),
    e.g. the reference described at a rendering chosen for that query."""
    return _bin_shares(cache, pairs, lambda q, r: (features[(q, r)][0][cache["valid"][q]],
                                                   features[(q, r)][1][cache["valid"][r]]), threshold)


def search_inlier_shares(cache: dict, pairs: Sequence[tuple[int, int, int]], rotated: Sequence[dict[int, torch.Tensor]],
                         search, threshold: float = 0.1) -> dict[str, float | int]:
    """:func:`feature_inlier_shares` of the frozen features with the in-plane rotation search
    (:class:`cogpose.features.inplane.InPlaneSearch`): ``rotated[k][view]`` = the view's features ``[N, D]`` (all
    stored points) with its crop rotated by ``search.thetas[k]`` (``k = 0``: unrotated); per pair the query's
    rotation is the one ``search.choose`` picks against the unrotated reference."""
    if len(rotated) != search.angles:
        raise InputError(f"rotated: {len(rotated)} rotations given, the search has {search.angles}")

    def describe(q: int, r: int) -> tuple[torch.Tensor, torch.Tensor]:
        vq, vr = cache["valid"][q], cache["valid"][r]
        allk = torch.stack([rot[q] for rot in rotated])[:, None].float()  # [K, 1, N, D]
        idx, _ = search.choose(allk, rotated[0][r][None].float(), cache["points"][q][None].float(),
                               cache["points"][r][None].float(), vq[None], vr[None])  # fmt: skip
        return search.pick(allk, idx)[0][vq], rotated[0][r][vr]

    return _bin_shares(cache, pairs, describe, threshold)


def cache_point_pixels(view: Any, name: str, n_store: int, seed: int = 0) -> np.ndarray:
    """The full-image pixels ``[n_store, 2]`` float32 (u, v) of the points the view cache stores for ``view`` under
    ``name`` (the cache's seeded sampling, :func:`cogpose.data.view_cache.view_sample`; padding repeats a pixel)."""
    from cogpose.data.view_cache import view_sample

    return view_sample(view, name, n_store, seed)[1].astype(np.float32)


def novel_view_inlier_shares(cache: dict, pairs: Sequence[tuple[int, int, int]], views: dict[int, Any], search,
                             backbone: torch.nn.Module, threshold: float = 0.1,
                             gt_render: bool = False) -> dict[str, Any]:
    """:func:`feature_inlier_shares` of ``backbone`` with the novel views of the reference
    (:class:`cogpose.features.novel_view.NovelViewSearch`): per pair the query's masked features against the
    reference's at the candidate ``search.choose`` picks. ``views``: ``{cache index: view}`` (``rgb, depth, K,
    mask``) of every view of ``pairs``; the cache's points are described (its seeded sampling).

    ``gt_render``: instead of the search, the reference rendered by the query's camera under the GT relative
    pose (what the search would reach with a perfect choice on an infinitely fine grid).

    Returns the per-bin shares (as :func:`feature_inlier_shares`) and ``ms_reference`` (describing one
    reference's candidates), ``ms_query`` (one query's pass plus one choice), ``chosen`` ``{(q, r): index}``
    (with ``search.refine``: ``(index, refined)``), ``features`` ``{(q, r): (query [N, D], reference [M, D])}`` (all
    stored points, as the cache's ``feats``)."""
    meta = cache.get("meta", {})
    n_store = int(meta.get("n_store", cache["points"].shape[1]))
    seed = int(meta.get("seed", 0))
    pix = {v: cache_point_pixels(views[v], str(cache["name"][v]), n_store, seed)
           for v in sorted({v for p in pairs for v in p[:2]})}  # fmt: skip
    q_feats, t_q, t_r, t_c, desc, chosen = {}, [], [], [], {}, {}
    by_ref: dict[int, list[tuple[int, int, int]]] = {}
    for p in pairs:
        by_ref.setdefault(p[1], []).append(p)
    for r, group in by_ref.items():
        P, val = cache["points"][r].float(), cache["valid"][r]
        nv = own = cloud = None
        if gt_render:  # the reference's own features and its splatted cloud, once for all its queries
            own, cloud = search.describe_query(backbone, views[r], pix[r]), search.cloud(views[r])
        else:
            t0 = time.perf_counter()
            nv = search.describe_reference(backbone, views[r], P, pix[r], val)
            t_r.append(time.perf_counter() - t0)
        for q, _, _ in group:
            if q not in q_feats:
                t0 = time.perf_counter()
                q_feats[q] = search.describe_query(backbone, views[q], pix[q])
                t_q.append(time.perf_counter() - t0)
            vq = cache["valid"][q]
            if gt_render:
                T = (cache["pose"][q] @ torch.linalg.inv(cache["pose"][r])).double()
                got = search.describe_at(backbone, views[r], P, val, T, K=torch.as_tensor(np.asarray(views[q].K)),
                                         size_hw=tuple(np.asarray(views[q].depth).shape), cloud=cloud)  # fmt: skip
                fr = own if got is None else torch.where(got[1][:, None], got[0][0], own)
            else:
                t0 = time.perf_counter()
                motions: dict | None = {} if search.refine else None
                k, support = search.choose(q_feats[q][vq], cache["points"][q][vq].float(), nv, P, motions)
                fr, chosen[(q, r)] = search.pick(nv, k), k
                if search.refine:
                    fr, refined = search.refine_choice(backbone, views[r], views[q], q_feats[q][vq],
                                                       cache["points"][q][vq].float(), nv, P, k, support,
                                                       motions)  # fmt: skip
                    chosen[(q, r)] = (k, refined)
                t_c.append(time.perf_counter() - t0)
            desc[(q, r)] = (q_feats[q], fr)
    res: dict[str, Any] = dict(pair_feature_shares(cache, pairs, desc, threshold))
    res["ms_reference"] = 1000 * float(np.mean(t_r)) if t_r else float("nan")
    res["ms_query"] = 1000 * (float(np.mean(t_q)) + (float(np.mean(t_c)) if t_c else 0.0))
    res["chosen"], res["features"] = chosen, desc
    return res
