"""Training pairs for a network that reads the reference's novel views (:mod:`cogpose.features.novel_view`).

With ``PoseEstimator(novel_views=...)`` the network is given the query's features with its background blacked out
and the reference's features in a re-rendering of the reference near the query's viewpoint; the shipped network
was trained on neither. This module writes a *pair cache* of such inputs from a view cache and its shards, in the
view-cache format (:mod:`cogpose.data.view_cache`), so that the trainer reads it as any other cache
(``data.train: [that folder]``): every pair is stored as two views of an object of its own (``obj_id`` = the
pair's index), the query with its masked features and the reference with the features of its rendering.

The rendering: the search (:class:`~cogpose.features.novel_view.NovelViewSearch`) picks, per pair, one of 68
viewpoints 40 deg apart (and quarter-turn rolls), so its choice is off the true viewpoint by up to a few tens of
degrees, or is the reference itself. Running that search per training pair costs ~3 s (68 renderings); instead
each pair renders the reference once, by the query's camera under the GT relative pose turned about the object's
centroid by a random rotation of up to ``jitter_deg`` (uniform angle, random axis), and a share ``own_share`` of
the pairs keeps the reference's own masked features (the search's candidate 0). Points the rendering does not see
keep the reference's own features, as :meth:`NovelViewSearch.pick` does. ~0.1 s per pair on one CPU thread.

``mode="search"`` instead gives the network exactly what the estimator gives it: each reference's 68 candidate
renderings (:meth:`NovelViewSearch.describe_reference`) and per query the one :meth:`NovelViewSearch.choose` picks.
It costs ~3 s per reference, so the pairs come in groups of ``per_reference`` queries of one reference
(:func:`draw_grouped_pairs`).

The trainer draws either view of a pair as the query (the cached sampler flips pairs at random): half the samples
have the rendered view as the query. Left so on purpose: both are views of one surface described from nearby
viewpoints, the GT pose is exact either way, and the sampler stays the one every recipe uses.

Written in files of ``per_file`` pairs, each atomically; a run that stops resumes at the first missing file (the
pair list is a pure function of the seed).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cogpose.errors import InputError

__all__ = ["NovelPairConfig", "draw_pairs", "draw_grouped_pairs", "build_novel_pair_cache"]


@dataclass(frozen=True)
class NovelPairConfig:
    """Options of :func:`build_novel_pair_cache`.

    Attributes:
        pairs: how many pairs to write.
        bin_weights: share of the pairs per GT-rotation bin (0-30, 30-60, 60-90, 90-120, 120-180 deg); the
            default weights the widest bin 1.5 as the shipped recipe (configs/train_cpu_wide_full.yaml) does.
        jitter_deg: the rendering's viewpoint is the GT one turned by up to this angle (deg) about a random axis.
        own_share: share of the pairs whose reference keeps its own features (no rendering).
        per_file: pairs per output file (the unit of resumption; with ``mode="search"`` rounded up to whole
            groups of ``per_reference``).
        seed: the pair list, the jitters and the choice of ``own_share`` pairs.
        mode: ``"jitter"`` (the rendering near the GT viewpoint, above) or ``"search"`` (the estimator's own choice
            among the reference's candidate renderings; ``jitter_deg`` and ``own_share`` unused).
        per_reference: with ``mode="search"``, the queries drawn per reference (its renderings serve them all).
    """

    pairs: int = 2400
    bin_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.5)
    jitter_deg: float = 30.0
    own_share: float = 0.1
    per_file: int = 200
    seed: int = 0
    mode: str = "jitter"
    per_reference: int = 4

    def __post_init__(self) -> None:
        if self.mode not in ("jitter", "search"):
            raise InputError(f"novel pairs: mode must be 'jitter' or 'search', got {self.mode!r}")
        if self.per_reference < 1:
            raise InputError(f"novel pairs: per_reference must be >= 1, got {self.per_reference}")
        if self.pairs < 1 or self.per_file < 1:
            raise InputError(f"novel pairs: pairs and per_file must be >= 1, got {self.pairs} / {self.per_file}")
        if not 0.0 <= self.own_share <= 1.0:
            raise InputError(f"novel pairs: own_share must be in [0, 1], got {self.own_share}")
        if not 0.0 <= self.jitter_deg <= 180.0:
            raise InputError(f"novel pairs: jitter_deg must be in [0, 180], got {self.jitter_deg}")


def _usable_objects(cache: dict, bin_weights: Sequence[float]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The views' rotations ``[V, 3, 3]`` and, per object, its views with at least 32 valid points (the cached
    sampler's rule); checks ``bin_weights`` has one weight per rotation bin."""
    from cogpose.data.view_cache import ROTATION_BINS, object_views

    if len(bin_weights) != len(ROTATION_BINS):
        raise InputError(f"novel pairs: bin_weights needs {len(ROTATION_BINS)} weights, got {len(bin_weights)}")
    objects = object_views(cache["obj_id"].numpy(), (cache["valid"].sum(1) >= 32).numpy())
    return cache["pose"][:, :3, :3].double().numpy(), [idx for _, idx in objects]


def draw_pairs(cache: dict, n: int, bin_weights: Sequence[float], seed: int) -> np.ndarray:
    """``n`` pairs ``[n, 3]`` (query view, reference view, bin) of views of one object from ``cache``
    (:func:`cogpose.data.view_cache.load_view_cache`), the bins drawn with ``bin_weights`` (bins without pairs are
    left out), each pair uniformly among the bin's; sorted by reference view (a file's references are rendered
    from few views)."""
    from cogpose.data.view_cache import ROTATION_BINS, _by_bin, view_pair_angles

    R, objects = _usable_objects(cache, bin_weights)
    per_bin: list[list[np.ndarray]] = [[] for _ in ROTATION_BINS]
    for idx in objects:
        a, b = np.triu_indices(len(idx), 1)
        for k, p in enumerate(_by_bin(np.stack([idx[a], idx[b]], 1), view_pair_angles(R[idx])[a, b])):
            if len(p):  # the object's pairs in this bin, as the cached sampler bins them
                per_bin[k].append(p)
    pools = [np.concatenate(p) if p else np.zeros((0, 2), np.int64) for p in per_bin]
    w = np.asarray(bin_weights, dtype=np.float64) * np.array([len(p) > 0 for p in pools])
    if w.sum() <= 0:
        raise InputError("novel pairs: the cache has no two views of one object")
    rng = np.random.default_rng(int(seed))
    bins = rng.choice(len(w), size=int(n), p=w / w.sum())
    out = np.zeros((int(n), 3), np.int64)
    for i, k in enumerate(bins):
        q, r = pools[k][int(rng.integers(len(pools[k])))]
        out[i] = (q, r, k) if rng.random() < 0.5 else (r, q, k)
    return out[np.argsort(out[:, 1], kind="stable")]


def draw_grouped_pairs(cache: dict, n: int, per_reference: int, bin_weights: Sequence[float], seed: int) -> np.ndarray:
    """``n`` pairs ``[n, 3]`` (query view, reference view, bin) in groups of ``per_reference`` that share their
    reference: a reference drawn uniformly among the views with a partner, then each query's bin by
    ``bin_weights`` among the bins where it has partners and the query uniformly in it (repeats allowed)."""
    from cogpose.data.view_cache import ROTATION_BINS, view_pair_angles

    R, objects = _usable_objects(cache, bin_weights)
    partners: dict[int, list[np.ndarray]] = {}  # view -> per bin, its partner views
    for idx in objects:
        ang = view_pair_angles(R[idx])
        for a, v in enumerate(idx):
            other = np.arange(len(idx)) != a
            partners[int(v)] = [idx[other & (ang[a] >= lo) & (ang[a] < hi)] for lo, hi in ROTATION_BINS]
    refs = sorted(partners)
    if not refs:
        raise InputError("novel pairs: the cache has no two views of one object")
    rng = np.random.default_rng(int(seed))
    w0 = np.asarray(bin_weights, dtype=np.float64)
    out = []
    while len(out) < n:
        r = refs[int(rng.integers(len(refs)))]
        w = w0 * np.array([len(p) > 0 for p in partners[r]])
        if w.sum() <= 0:
            continue
        for _ in range(min(per_reference, n - len(out))):
            k = int(rng.choice(len(w), p=w / w.sum()))
            out.append((int(partners[r][k][int(rng.integers(len(partners[r][k])))]), r, k))
    return np.asarray(out, dtype=np.int64).reshape(-1, 3)


def _random_rotation(rng: np.random.Generator, max_deg: float) -> torch.Tensor:
    """A rotation ``[3, 3]`` float64 by a uniform angle in ``[0, max_deg]`` about a uniformly random axis."""
    from cogpose.geometry.transforms import axis_angle_to_matrix

    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    return axis_angle_to_matrix(torch.from_numpy(axis * math.radians(float(rng.uniform(0.0, max_deg)))))


def _search_views(backbone: torch.nn.Module, cache: dict, views: dict[int, Any], q: int, r: int,
                  search: Any, own: dict[int, torch.Tensor], pix: dict[int, np.ndarray],
                  candidates: dict[int, Any]) -> tuple:
    """``mode="search"``: the query's masked features and the reference's at the candidate the search picks
    ``([n_store, D], [n_store, D], not the reference itself)``."""
    if q not in own:
        own[q] = search.describe_query(backbone, views[q], pix[q])
    P, val = cache["points"][r].float(), cache["valid"][r].bool()
    if r not in candidates:
        candidates.clear()  # the pairs come grouped by reference: one reference's renderings at a time
        candidates[r] = search.describe_reference(backbone, views[r], P, pix[r], val)
    vq = cache["valid"][q].bool()
    k, _ = search.choose(own[q][vq], cache["points"][q][vq].float(), candidates[r], P)
    return own[q], search.pick(candidates[r], k), k != 0


def _pair_views(backbone: torch.nn.Module, cache: dict, views: dict[int, Any], q: int, r: int,
                rng: np.random.Generator, config: NovelPairConfig, search: Any,
                own: dict[int, torch.Tensor], pix: dict[int, np.ndarray], clouds: dict[int, tuple]) -> tuple:
    """The query's masked features and the reference's rendered ones ``([n_store, D], [n_store, D], rendered)``."""
    for v in (q, r):
        if v not in own:
            own[v] = search.describe_query(backbone, views[v], pix[v])  # the view masked, as the estimator's query
    if rng.random() < config.own_share:
        return own[q], own[r], False
    if r not in clouds:
        clouds[r] = search.cloud(views[r])
    got = render_near_query(backbone, search, cache, views, q, r, rng, config.jitter_deg, clouds[r])
    if got is None:
        return own[q], own[r], False
    f, seen = got
    return own[q], torch.where(seen[:, None], f[0], own[r]), True


def render_near_query(backbone: torch.nn.Module, search: Any, cache: dict, views: dict[int, Any], q: int, r: int,
                      rng: np.random.Generator, jitter_deg: float, cloud: tuple) -> tuple | None:
    """The reference ``r`` rendered by the query ``q``'s camera under the GT relative pose turned by a random
    rotation of up to ``jitter_deg`` about the reference's centroid, and described there
    (:meth:`~cogpose.features.novel_view.NovelViewSearch.describe_at`: ``(feats [1, M, D], seen [M])`` or None)."""
    from cogpose.geometry.transforms import make_transform

    P, val = cache["points"][r].double(), cache["valid"][r].bool()
    T_gt = (cache["pose"][q].double() @ torch.linalg.inv(cache["pose"][r].double()))  # reference cam -> query cam
    c = T_gt[:3, :3] @ P[val].mean(0) + T_gt[:3, 3]  # the centroid in the query camera
    Rj = _random_rotation(rng, jitter_deg)
    qv = views[q]
    return search.describe_at(backbone, views[r], P.float(), val, make_transform(Rj, c - Rj @ c) @ T_gt,
                              K=torch.as_tensor(np.asarray(qv.K)), size_hw=tuple(np.asarray(qv.depth).shape),
                              cloud=cloud)  # fmt: skip


def files_to_write(out: Path, n_items: int, per_file: int, desc: str, progress: bool) -> tuple[int, list[int], Any]:
    """The files ``out/shard-XXXXXX.pt`` of ``n_items`` pairs, ``per_file`` each, that are not written yet:
    ``(n_files, their indices, a tqdm bar of the pairs started at the written ones, or None)``."""
    n_files = math.ceil(n_items / per_file)
    todo = [k for k in range(n_files) if not (out / f"shard-{k:06d}.pt").is_file()]
    bar = None
    if progress:
        from tqdm import tqdm

        done = sum(min(per_file, n_items - k * per_file) for k in range(n_files) if k not in todo)
        bar = tqdm(total=n_items, initial=done, desc=desc, unit="pair")
    return n_files, todo, bar


def build_novel_pair_cache(cache_dir: str | Path, shards: str | Path, out: str | Path, backbone: torch.nn.Module,
                           backbone_name: str = "xfeat_mnv2", config: NovelPairConfig | None = None,
                           progress: bool = True, backbone_opts: dict[str, Any] | None = None) -> Path:
    """Write the pair cache of the view cache ``cache_dir`` (built from the synth folder ``shards``) to ``out``
    (see the module docstring); returns ``out``. Existing files of an earlier run with the same parameters are
    kept (resume); other parameters are an error. ``backbone_opts`` (e.g. ``{"finetuned": PATH}``: what
    ``backbone`` was built with, the view cache's frozen features are not read) are recorded in the cache's
    parameters, so that a resume with other weights is refused."""
    from cogpose.data.view_cache import CACHE_VERSION, _cache_meta, cache_shard_views, load_view_cache, view_sample
    from cogpose.features.novel_view import NovelViewSearch
    from cogpose.io import atomic_write_bytes

    config = config or NovelPairConfig()
    cache = load_view_cache(cache_dir)
    meta = cache["meta"]
    if meta["backbone"] != backbone_name:
        raise InputError(f"novel pairs: the view cache {cache_dir} is of backbone {meta['backbone']}, not {backbone_name}")
    out = Path(out)
    params = {"version": CACHE_VERSION, "backbone": backbone_name, "n_store": int(meta["n_store"]),
              "image_size": int(meta["image_size"]), "seed": int(meta["seed"]),
              "novel_pairs": {**dataclasses.asdict(config), "bin_weights": list(config.bin_weights),
                              "source": str(cache_dir)}}  # fmt: skip
    if backbone_opts:  # absent for the frozen backbone: the caches written before the option keep their parameters
        params["backbone_opts"] = {k: str(v) for k, v in sorted(backbone_opts.items())}
    _cache_meta(out, params)
    per_file = config.per_file
    if config.mode == "search":
        pairs = draw_grouped_pairs(cache, config.pairs, config.per_reference, config.bin_weights, config.seed)
        per_file = math.ceil(per_file / config.per_reference) * config.per_reference  # whole groups per file
    else:
        pairs = draw_pairs(cache, config.pairs, config.bin_weights, config.seed)
    n_files, todo, bar = files_to_write(out, len(pairs), per_file, "novel pairs", progress)
    n_store, image_size, seed = int(meta["n_store"]), int(meta["image_size"]), int(meta["seed"])
    rendered = 0
    search = NovelViewSearch(image_size=image_size)
    for k in todo:
        chunk = pairs[k * per_file : (k + 1) * per_file]
        views = cache_shard_views(cache, sorted({int(v) for v in chunk[:, :2].ravel()}), shards)
        pix = {v: view_sample(views[v], str(cache["name"][v]), n_store, seed)[1] for v in views}
        own: dict[int, torch.Tensor] = {}
        clouds: dict[int, tuple] = {}
        candidates: dict[int, Any] = {}
        rec: dict[str, list] = {"points": [], "valid": [], "feats": [], "pose": [], "obj_id": [], "name": []}
        for j, (q, r, _) in enumerate(chunk.tolist()):
            i = k * per_file + j
            if config.mode == "search":
                fq, fr, did = _search_views(backbone, cache, views, q, r, search, own, pix, candidates)
            else:
                rng = np.random.default_rng([config.seed, i])
                fq, fr, did = _pair_views(backbone, cache, views, q, r, rng, config, search, own, pix, clouds)
            rendered += int(did)
            for v, f, tag in ((q, fq, "query"), (r, fr, "reference")):
                rec["points"].append(cache["points"][v])
                rec["valid"].append(cache["valid"][v])
                rec["feats"].append(f.to(torch.float16))
                rec["pose"].append(cache["pose"][v].double())
                rec["obj_id"].append(i)
                rec["name"].append(f"pair{i:06d}:{tag}:{cache['name'][v]}")
            if bar is not None:
                bar.update(1)
        obj = {key: torch.stack(val) for key, val in rec.items() if key not in ("obj_id", "name")}
        obj["obj_id"] = torch.tensor(rec["obj_id"], dtype=torch.int64)
        obj["name"] = rec["name"]
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(buf.getvalue(), out / f"shard-{k:06d}.pt")
    if bar is not None:
        bar.close()
    summary = {"pairs": int(len(pairs)), "files": n_files, "written_now": len(todo),
               "rendered_now": rendered, "bins": np.bincount(pairs[:, 2], minlength=5).tolist()}  # fmt: skip
    (out / "pairs_summary.json").write_text(json.dumps(summary, indent=1))
    return out
