"""Per-view cache of what is fixed for a view during training: sampled points and frozen backbone features.

The backbone is frozen (paper Sec. 3.1), so the features of a view do not change during training; neither does
its back-projected cloud. :func:`build_view_cache` computes, once per annotated view of a shard folder, a random
sample of ``n_store`` points of the masked depth (mm, camera frame) and the backbone's features at them, and
writes them beside the shards (``CACHE/shard-XXXXXX.pt``, one file per shard, written atomically, so an
interrupted build resumes at the first missing shard). :class:`CachedPairDataset` then draws training pairs
from the cache with no image decoding and no backbone pass.

What the cache changes for training (measured in ``benchmarks/bench_train_throughput.py``):

* kept: a fresh random subset of ``n_fine`` of the stored points (and a fresh FPS subset) at every use, every
  pairing of two views of an object (not just views that meet in a streaming buffer), the GT pose;
* lost: photometric augmentation at training time (the colour jitter of ``cogpose synth`` is applied once, at
  render time, so each view keeps the one it was rendered with) and points beyond the ``n_store`` sampled ones.

Pair sampling: an object is drawn uniformly, then a GT-rotation bin (from the bins whose upper edge is at most
the current ``max_rotation_deg``) with probabilities ``bin_weights``, then a pair of its views in that bin
(bins without pairs for that object are skipped). ``max_rotation_deg`` can grow with the sample index
(``curriculum``: ``[[pair_index, max_deg], ...]``, piecewise constant), which gives a small-to-large rotation
curriculum that still keeps the easy pairs in the mix.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from cogpose.errors import InputError
from cogpose.geometry.transforms import invert, rotation_angle_deg

__all__ = ["CACHE_VERSION", "ROTATION_BINS", "build_view_cache", "load_view_cache", "view_records", "view_crop", "view_sample",
           "cache_shard_views", "CachedPairDataset", "cache_dir_for", "rolled_name", "object_views", "view_pair_angles"]

CACHE_VERSION = 1
#: GT relative rotation bins (deg, [lo, hi)) of the pair sampler; the wide-baseline yardstick uses the same ones
ROTATION_BINS: tuple[tuple[float, float], ...] = ((0.0, 30.0), (30.0, 60.0), (60.0, 90.0), (90.0, 120.0), (120.0, 180.01))


def cache_dir_for(shard_dir: str | Path, backbone: str) -> Path:
    """Default cache folder of a shard folder for a backbone: ``SHARDS/cache_<backbone>``."""
    return Path(shard_dir) / f"cache_{backbone}"


def rolled_name(backbone_name: str, roll_deg: float) -> str:
    """The cache name of ``backbone_name`` run on crops rotated by ``roll_deg`` (``xfeat_mnv2+roll090``): the
    caches of the in-plane rotation search (``cogpose cache-views --roll DEG``, ``CachedPairDataset(rolled=...)``)."""
    deg = float(roll_deg) % 360.0
    if abs(deg - round(deg)) > 1e-6:
        raise InputError(f"roll: whole degrees only, got {roll_deg}")
    return f"{backbone_name}+roll{int(round(deg)):03d}"


def build_view_cache(
    shard_dir: str | Path,
    backbone: torch.nn.Module,
    backbone_name: str,
    out: str | Path | None = None,
    n_store: int = 1024,
    image_size: int = 224,
    min_visib_fract: float = 0.3,
    min_px_visib: int = 200,
    min_points: int = 64,
    seed: int = 0,
    batch_size: int = 16,
    progress: bool = True,
) -> Path:
    """Cache points + features of every annotated view of ``shard_dir`` (see the module docstring).

    Returns the cache folder (``out``, default :func:`cache_dir_for`). Shards already cached with the same
    parameters are skipped.
    """
    from cogpose.data.shards import (
        candidate_instances,
        decode_sample,
        decoded_view,
        expand_shards,
        iter_shard_samples,
        parse_meta,
    )

    urls = expand_shards(shard_dir)
    out = Path(out) if out is not None else cache_dir_for(shard_dir, backbone_name)
    params = {"version": CACHE_VERSION, "backbone": backbone_name, "n_store": int(n_store), "image_size": int(image_size),
              "min_visib_fract": float(min_visib_fract), "min_px_visib": int(min_px_visib), "seed": int(seed)}  # fmt: skip
    _cache_meta(out, params)
    for url, target in _missing_targets([(u, out / (Path(u).stem + ".pt")) for u in urls], f"cache {Path(shard_dir).name}",
                                        "shard", progress):  # fmt: skip
        writer = _ViewRecords(backbone, n_store, image_size, seed, batch_size)
        for sample in iter_shard_samples([url]):
            try:
                meta = parse_meta(sample)
            except InputError:
                continue
            cands = candidate_instances(meta, min_visib_fract, min_px_visib)
            if not cands:
                continue
            try:
                d = decode_sample(sample, meta)
            except InputError:
                continue
            for i in cands:
                view = decoded_view(d, i, min_points)
                if view is not None:
                    writer.add(view, view.pose, int(view.obj_id), view.name)
        writer.save(target)
    return out


def _missing_targets(items: list[tuple[Any, Path]], desc: str, unit: str, progress: bool) -> Iterator[tuple[Any, Path]]:
    """The ``(item, target file)`` pairs whose target does not exist yet (resume), with a progress bar over all."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), desc=desc, unit=unit)
    for item, target in items:
        if not target.is_file():
            yield item, target
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()


def view_sample(view: Any, name: str, n_store: int, seed: int) -> tuple[Any, np.ndarray]:
    """The cache's sampling of a view (``depth, K, mask``): the ``n_store`` points drawn with a seed from
    ``(seed, name)`` (a :func:`cogpose.geometry.pointcloud.random_subsample` result: ``points [n_store, 3]`` mm,
    ``valid``, ``idx``) and their full-image pixels ``[n_store, 2]`` int64 (u, v; padding repeats a pixel)."""
    from cogpose.geometry.pointcloud import backproject, random_subsample

    pts, uv = backproject(view.depth, view.K, view.mask)
    gen = torch.Generator().manual_seed(_stable_seed(int(seed), name))
    sub = random_subsample(torch.from_numpy(pts), int(n_store), generator=gen)
    return sub, uv[sub.idx.numpy()]


def view_crop(view: Any, name: str, n_store: int, image_size: int, seed: int) -> tuple[Any, np.ndarray, np.ndarray]:
    """:func:`view_sample` of a view (``rgb, depth, K, mask``) with the mask's square crop ``[S, S, 3]`` uint8 and
    the points' crop pixels ``[n_store, 2]``: ``(sample, crop, crop pixels)``."""
    from cogpose.data.sampling import crop_around_mask

    sub, uv = view_sample(view, name, n_store, seed)
    crop, uv_crop = crop_around_mask(view.rgb, view.mask, uv, size=int(image_size))
    return sub, crop, uv_crop


class _ViewRecords:
    """Collects the cached record of views (points, valid, features, pose, obj_id, name) of one cache file;
    backbone calls are batched (``batch_size`` views)."""

    def __init__(self, backbone: torch.nn.Module, n_store: int, image_size: int, seed: int, batch_size: int):
        self.backbone, self.n_store, self.image_size = backbone, int(n_store), int(image_size)
        self.seed, self.batch_size = int(seed), int(batch_size)
        self.dev = next((p.device for p in backbone.parameters()), torch.device("cpu"))
        self.rec: dict[str, list] = {"points": [], "valid": [], "feats": [], "pose": [], "obj_id": [], "name": []}
        self.pending: list[tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]] = []

    def add(self, view: Any, pose: np.ndarray, obj_id: int, name: str) -> None:
        """One view (``rgb, depth, K, mask`` attributes); ``pose [4, 4]`` (all NaN when unknown)."""
        sub, crop, uv_crop = view_crop(view, name, self.n_store, self.image_size, self.seed)
        self.pending.append((crop, uv_crop, sub.points.float(), sub.valid))
        self.rec["points"].append(sub.points.float())
        self.rec["valid"].append(sub.valid)
        self.rec["pose"].append(torch.from_numpy(np.asarray(pose, dtype=np.float64)))
        self.rec["obj_id"].append(int(obj_id))
        self.rec["name"].append(name)
        if len(self.pending) >= self.batch_size:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        imgs = torch.from_numpy(np.stack([p[0] for p in self.pending])).to(self.dev)
        uvs = torch.from_numpy(np.stack([p[1] for p in self.pending])).to(self.dev)
        pts = torch.stack([p[2] for p in self.pending]).to(self.dev)
        val = torch.stack([p[3] for p in self.pending]).to(self.dev)
        # a backbone that also describes the 3D points (cogpose.features.described) is given them, as
        # cogpose.features.common.backbone_features does (this layer does not import the features)
        kw = {"points": pts, "valid": val} if getattr(self.backbone, "needs_points", False) else {}
        with torch.no_grad():
            f = self.backbone(imgs, uvs, **kw).float().cpu()
        self.rec["feats"].extend(f.to(torch.float16))
        self.pending.clear()

    def save(self, target: Path) -> None:
        """Write the record atomically to ``target`` (an empty record when no view was added)."""
        from cogpose.io import atomic_write_bytes

        self._flush()
        rec, n = self.rec, self.n_store
        if rec["points"]:
            obj = {
                "points": torch.stack(rec["points"]), "valid": torch.stack(rec["valid"]),
                "feats": torch.stack(rec["feats"]), "pose": torch.stack(rec["pose"]),
                "obj_id": torch.tensor(rec["obj_id"], dtype=torch.int64), "name": rec["name"],
            }  # fmt: skip
        else:
            obj = {"points": torch.zeros(0, n, 3), "valid": torch.zeros(0, n, dtype=torch.bool),
                   "feats": torch.zeros(0, n, 0, dtype=torch.float16), "pose": torch.zeros(0, 4, 4, dtype=torch.float64),
                   "obj_id": torch.zeros(0, dtype=torch.int64), "name": []}  # fmt: skip
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(buf.getvalue(), target)


def _cache_meta(out: Path, params: dict) -> None:
    """Write ``out/cache_meta.json`` or check that an existing one has the same parameters."""
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "cache_meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if old != params:
            raise InputError(f"cache {out}: built with other parameters ({old}); remove it or pass another --out")
    else:
        meta_path.write_text(json.dumps(params, indent=1))


def view_folders(root: str | Path) -> dict[str, list[Path]]:
    """The view folders of an unlabeled collection ``ROOT/<object>/<view>/`` (each view folder as read by
    :meth:`cogpose.data.views.RGBDView.from_folder`): ``{object name: [view folders, sorted]}``, objects with
    at least two views only."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: folder of object folders not found")
    out = {}
    for obj in sorted(p for p in root.iterdir() if p.is_dir()):
        views = sorted(v for v in obj.iterdir() if v.is_dir() and (v / "depth.png").is_file())
        if len(views) >= 2:
            out[obj.name] = views
    if not out:
        raise InputError(
            f"{root}: no object folder with two or more view folders (expected ROOT/<object>/<view>/ with "
            "rgb.png, depth.png, mask.png, camera.json in each view folder)"
        )
    return out


def build_folder_view_cache(
    root: str | Path,
    backbone: torch.nn.Module,
    backbone_name: str,
    out: str | Path,
    n_store: int = 1024,
    image_size: int = 224,
    seed: int = 0,
    batch_size: int = 16,
    progress: bool = True,
) -> Path:
    """The view cache of an unlabeled collection ``ROOT/<object>/<view>/`` (:func:`view_folders`): the same
    format as :func:`build_view_cache` with unknown poses (NaN), one file per object (resumable). A
    ``reference_pose.json`` in a view folder is ignored: the collection is used without poses."""
    from cogpose.data.views import RGBDView

    objects = view_folders(root)
    out = Path(out)
    _cache_meta(out, {"version": CACHE_VERSION, "backbone": backbone_name, "n_store": int(n_store),
                      "image_size": int(image_size), "seed": int(seed), "source": "view folders"})  # fmt: skip
    nan_pose = np.full((4, 4), np.nan)
    items = [((k, name, folders), out / f"shard-{k:06d}.pt") for k, (name, folders) in enumerate(objects.items())]
    for (k, name, folders), target in _missing_targets(items, f"cache {Path(root).name}", "object", progress):
        writer = _ViewRecords(backbone, n_store, image_size, seed, batch_size)
        for folder in folders:
            view = RGBDView.from_folder(folder)
            writer.add(view, nan_pose, k + 1, f"{name}/{folder.name}")
        writer.save(target)
    return out


def _stable_seed(seed: int, key: str) -> int:
    import hashlib

    return (int(hashlib.sha1(f"{seed}:{key}".encode()).hexdigest()[:12], 16)) & ((1 << 62) - 1)


def load_view_cache(cache: str | Path | Sequence[str | Path]) -> dict:
    """All cached views of one or more cache folders, concatenated: ``points [V, S, 3]``, ``valid [V, S]``,
    ``feats [V, S, D]`` (float16), ``pose [V, 4, 4]``, ``obj_id [V]`` (made unique per folder: folders with
    different object pools may reuse ids), ``name`` (list), plus ``meta`` (the folder's build parameters)."""
    folders = [cache] if isinstance(cache, (str, Path)) else list(cache)
    parts, meta = [], None
    for k, folder in enumerate(folders):
        folder = Path(folder)
        mp = folder / "cache_meta.json"
        if not mp.is_file():
            raise InputError(f"view cache {folder}: no cache_meta.json (build it with `cogpose cache-views`)")
        m = json.loads(mp.read_text())
        if m.get("version") != CACHE_VERSION:
            raise InputError(f"view cache {folder}: version {m.get('version')}, expected {CACHE_VERSION}; rebuild it")
        if meta is not None and (m["backbone"], m["n_store"]) != (meta["backbone"], meta["n_store"]):
            raise InputError(f"view cache {folder}: backbone / n_store differ from {folders[0]}")
        meta = m
        files = sorted(folder.glob("shard-*.pt"))
        if not files:
            raise InputError(f"view cache {folder}: no shard-*.pt files")
        for f in files:
            obj = torch.load(f, map_location="cpu", weights_only=False)
            if len(obj["name"]):
                obj["obj_id"] = obj["obj_id"] + k * 1_000_000
                parts.append(obj)
    if not parts:
        raise InputError(f"view cache {cache}: no views")
    out = {key: torch.cat([p[key] for p in parts]) for key in ("points", "valid", "feats", "pose", "obj_id")}
    out["name"] = [n for p in parts for n in p["name"]]
    out["meta"] = meta
    return out


def cache_shard_views(cache: dict, views: Sequence[int], shards: str | Path) -> dict[int, Any]:
    """The RGB-D views behind ``views`` (indices into ``cache``, a :func:`cogpose.data.view_cache.load_view_cache` of
    the synth folder ``shards``), read again from the shards: ``{cache index: view}`` (InputError when one is
    missing)."""
    from cogpose.data.shards import decode_sample, decoded_view, expand_shards, iter_shard_samples, parse_meta

    by_key: dict[str, list[tuple[int, int]]] = {}  # sample key -> [(instance, cache index)]
    for v in views:
        key, inst = str(cache["name"][v]).rsplit("/", 1)
        by_key.setdefault(key, []).append((int(inst), int(v)))
    found: dict[int, Any] = {}
    for sample in iter_shard_samples(expand_shards(shards)):
        if sample.get("__key__") not in by_key:
            continue
        d = decode_sample(sample, parse_meta(sample))
        for inst, v in by_key[sample["__key__"]]:
            view = decoded_view(d, inst, 1)
            if view is not None:
                found[v] = view
    missing = sorted({int(v) for v in views} - set(found))
    if missing:
        raise InputError(f"cache_shard_views: {len(missing)} view(s) of the cache not found in {shards}, e.g. "
                         f"{cache['name'][missing[0]]}")
    return found


def _load_targets(targets: Any, data: dict) -> dict[tuple[int, int], torch.Tensor]:
    """``{(q, r): T_q_r [4, 4] float64}`` of pose-graph targets, both directions, checked against the cache's views."""
    from cogpose.data.pose_targets import PoseGraphTargets

    t = targets if isinstance(targets, PoseGraphTargets) else PoseGraphTargets.load(targets)
    names = list(data["name"])
    if t.names and (len(t.names) != len(names) or t.names != names):
        raise InputError("targets: the pose-graph targets were built on another view cache (its view names differ); "
                         "rebuild them with `python -m cogpose.train.pose_graph` on this cache")
    if len(t.pairs) and int(t.pairs.max()) >= len(names):
        raise InputError(f"targets: view index {int(t.pairs.max())} beyond the cache's {len(names)} views")
    out = {(q, r): torch.from_numpy(np.asarray(T, dtype=np.float64)) for (q, r), T in zip(t.pairs.tolist(), t.T)}
    for (q, r), T in list(out.items()):  # the reverse direction where the file has only one
        if (r, q) not in out:
            out[(r, q)] = invert(T)
    return out


def object_views(obj: np.ndarray, usable: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(object id, its usable view indices)`` for every object of ``obj [V]`` (a cache's ``obj_id``) with at least
    two views where ``usable [V]`` is True: the objects a pair sampler can draw from."""
    for o in np.unique(obj):
        idx = np.nonzero((obj == o) & usable)[0]
        if len(idx) >= 2:
            yield int(o), idx


def view_pair_angles(R: np.ndarray) -> np.ndarray:
    """The GT relative rotation (deg) ``[n, n]`` of every two views whose model -> camera rotations are
    ``R [n, 3, 3]``: the angle of ``R_a R_b^T``, what :data:`ROTATION_BINS` bin."""
    return np.asarray(rotation_angle_deg(np.einsum("aik,bjk->abij", R, R)))


def _by_bin(pairs: np.ndarray, angles: np.ndarray) -> list[np.ndarray]:
    """``pairs [P, 2]`` split by the :data:`ROTATION_BINS` of their rotation ``angles [P]`` (deg), order kept."""
    return [pairs[(angles >= lo) & (angles < hi)] for lo, hi in ROTATION_BINS]


class CachedPairDataset(IterableDataset):
    """Training pairs from a view cache (see the module docstring); the same dict keys as
    :func:`cogpose.data.sampling.make_pair_sample` minus the images, plus ``{s}_feats [n_fine, D]`` float32.

    Args:
        cache: cache folder(s) (:func:`load_view_cache`) or an already loaded cache dict.
        n_fine, n_coarse: points per cloud and FPS subset.
        pairs_per_epoch: length of an epoch (pairs) for this rank.
        seed, epoch, rank, world_size: the stream of a rank in an epoch is a pure function of them.
        bin_weights: sampling weight per GT-rotation bin (0-30, 30-60, 60-90, 90-120, 120-180).
        max_rotation_deg: only bins whose upper edge is <= this (or the curriculum's current value).
        curriculum: ``[[pair_index, max_deg], ...]`` sorted by index: from global pair index ``pair_index``
            (``epoch * pairs_per_epoch + i``) on, ``max_deg`` replaces ``max_rotation_deg``.
        shuffle: False gives a fixed pair list for validation (the same pairs every epoch).
        ignore_poses: label-free pairs (``cogpose adapt``): any two views of an object, drawn uniformly, and the
            samples carry no ``T_q_r`` (``has_gt`` False), so no loss can read a pose. Views with unknown (NaN)
            poses, as :func:`build_folder_view_cache` writes them, need it.
        max_index_gap: with ``ignore_poses``, > 0 pairs only views at most this many places apart in the
            object's view order (the capture order: sorted view folder names, or the image order of shards),
            the label-free prior of a video: nearby frames see the object from nearby viewpoints. 0: any two.
        stored_points: each sample also carries its views' stored points, of which its ``n_fine`` are a random
            subset: ``{s}_stored_points [n_store, 3]`` (mm), ``{s}_stored_valid [n_store]`` and ``{s}_sel [n_fine]``
            (the subset's indices into them), for a point descriptor that describes a view from all its stored
            points, as the estimator's does from its 1024 (:func:`cogpose.features.described.append_described`).
            The pairs and subsets drawn are the same as without it.
        rolled: view caches of the same views described with the crop rotated in-plane by ``360 k / K`` deg,
            ``k = 1 .. K-1`` in that order (``cogpose cache-views --roll``; the same points): each sample also carries
            ``q_feats_rolled [K-1, n_fine, D]``, its query subset's features at those rotations, from which the
            trainer's in-plane rotation search chooses (:func:`cogpose.features.inplane.choose_in_batch`). The pairs
            and subsets drawn are the same as without them.
        targets: with ``ignore_poses``, label-free pose targets (:class:`cogpose.data.pose_targets.PoseGraphTargets`,
            or its file, e.g. from :mod:`cogpose.train.pose_graph`): only their pairs are drawn, by the bins of the *target's* rotation (``bin_weights``,
            ``curriculum`` act on those: no GT read), and each sample carries its target as ``T_q_r``
            (``has_gt`` True: the supervised terms train towards it).
    """

    def __init__(
        self,
        cache: str | Path | Sequence[str | Path] | dict,
        n_fine: int = 1024,
        n_coarse: int = 256,
        pairs_per_epoch: int = 4000,
        seed: int = 0,
        epoch: int = 0,
        rank: int = 0,
        world_size: int = 1,
        bin_weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0),
        max_rotation_deg: float = 180.0,
        curriculum: Sequence[Sequence[float]] | None = None,
        shuffle: bool = True,
        min_valid: int = 32,
        ignore_poses: bool = False,
        max_index_gap: int = 0,
        targets: Any = None,
        stored_points: bool = False,
        rolled: Sequence[dict] = (),
    ):
        super().__init__()
        self.stored_points = bool(stored_points)
        self.data = cache if isinstance(cache, dict) else load_view_cache(cache)
        self.rolled = list(rolled)
        for k, c in enumerate(self.rolled, 1):
            if c["name"] != self.data["name"] or not torch.equal(c["points"], self.data["points"]):
                raise InputError(f"rolled view cache {k} ({c.get('meta', {}).get('backbone')}): not the same views "
                                 "and points as the cache (build both from the same shards with `cogpose cache-views`)")
        if n_coarse > n_fine or n_coarse < 1:
            raise InputError(f"n_coarse: must be in [1, n_fine={n_fine}], got {n_coarse}")
        if n_fine > self.data["points"].shape[1]:
            raise InputError(f"n_fine: {n_fine} exceeds the {self.data['points'].shape[1]} points stored per view")
        if len(bin_weights) != len(ROTATION_BINS) or min(bin_weights) < 0 or sum(bin_weights) <= 0:
            raise InputError(f"bin_weights: expected {len(ROTATION_BINS)} non-negative weights, got {list(bin_weights)}")
        self.n_fine, self.n_coarse = int(n_fine), int(n_coarse)
        self.pairs_per_epoch = int(pairs_per_epoch)
        self.seed, self.epoch, self.rank, self.world_size = int(seed), int(epoch), int(rank), int(world_size)
        self.bin_weights = np.asarray(bin_weights, dtype=np.float64)
        self.max_rotation_deg = float(max_rotation_deg)
        self.curriculum = sorted((int(a), float(b)) for a, b in (curriculum or []))
        self.shuffle = bool(shuffle)
        self.ignore_poses = bool(ignore_poses)
        self.max_index_gap = int(max_index_gap)
        if self.max_index_gap < 0:
            raise InputError(f"max_index_gap: must be >= 0 (0 = any two views), got {max_index_gap}")
        if self.max_index_gap and not self.ignore_poses:
            raise InputError("max_index_gap: only for label-free pairs (ignore_poses=True); with poses the "
                             "sampler draws pairs by GT-rotation bin")
        if not self.ignore_poses and not bool(torch.isfinite(self.data["pose"]).all()):
            raise InputError("view cache: some views have no pose (an unlabeled collection); use ignore_poses=True "
                             "(data.cache.ignore_poses, as `cogpose adapt` does)")
        self.targets: dict[tuple[int, int], torch.Tensor] | None = None
        if targets is not None:
            if not self.ignore_poses:
                raise InputError("targets: pose-graph targets are for label-free pairs (ignore_poses=True)")
            self.targets = _load_targets(targets, self.data)
        nvalid = self.data["valid"].sum(1)
        ok = (nvalid >= min_valid).numpy()
        # pairs of views of one object, by GT-rotation bin
        R = self.data["pose"][:, :3, :3].numpy()
        obj = self.data["obj_id"].numpy()
        self.by_obj_bin: dict[int, list[np.ndarray]] = {}
        if self.targets is not None:  # only the targets' pairs, binned by the targets' own rotation
            tp = np.array([k for k in self.targets if k[0] < k[1] and ok[k[0]] and ok[k[1]]], dtype=np.int64).reshape(-1, 2)
            if len(tp):
                tang = rotation_angle_deg(torch.stack([self.targets[(int(q), int(r))][:3, :3] for q, r in tp])).numpy()
                for o in np.unique(obj[tp[:, 0]]):
                    m = obj[tp[:, 0]] == o
                    self.by_obj_bin[int(o)] = _by_bin(tp[m], tang[m])
        for o, idx in object_views(obj, ok) if self.targets is None else []:
            a, b = np.triu_indices(len(idx), 1)
            if self.ignore_poses:  # one list of all pairs, in the first bin (always allowed by draw)
                if self.max_index_gap:  # positions among all the object's views (dropped views keep theirs)
                    pos = np.nonzero(obj == o)[0].searchsorted(idx)
                    keep = pos[b] - pos[a] <= self.max_index_gap
                    a, b = a[keep], b[keep]
                pairs = np.stack([idx[a], idx[b]], 1)
                self.by_obj_bin[o] = [pairs] + [pairs[:0]] * (len(ROTATION_BINS) - 1)
                continue
            self.by_obj_bin[o] = _by_bin(np.stack([idx[a], idx[b]], 1), view_pair_angles(R[idx])[a, b])
        if not self.by_obj_bin:
            raise InputError("view cache: no object has two usable views")
        self.objects = sorted(self.by_obj_bin)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.pairs_per_epoch

    def max_deg_at(self, index: int) -> float:
        m = self.max_rotation_deg
        for start, deg in self.curriculum:
            if index >= start:
                m = deg
        return m

    def pair_counts(self) -> list[int]:
        """Number of candidate pairs per GT-rotation bin, over all objects."""
        return [int(sum(len(l[k]) for l in self.by_obj_bin.values())) for k in range(len(ROTATION_BINS))]

    def draw(self, rng: np.random.Generator, index: int) -> tuple[int, int]:
        """One pair ``(query view, reference view)`` of the stream, for pair index ``index`` (its curriculum)."""
        max_deg = self.max_deg_at(index)
        # the last bin's upper edge is 180.01 (so that exactly 180 deg falls in it): it counts as 180 here, else
        # max_deg 180 (the curricula's end) would never draw the 120-180 deg bin
        allowed = np.array([min(hi, 180.0) <= max_deg + 1e-6 or lo == 0.0 for lo, hi in ROTATION_BINS])
        for _ in range(100):
            o = self.objects[int(rng.integers(len(self.objects)))]
            lists = self.by_obj_bin[o]
            w = self.bin_weights * allowed * np.array([len(l) > 0 for l in lists])
            if w.sum() <= 0:
                continue
            k = int(rng.choice(len(w), p=w / w.sum()))
            a, b = lists[k][int(rng.integers(len(lists[k])))]
            return (int(a), int(b)) if rng.random() < 0.5 else (int(b), int(a))
        raise InputError(f"view cache: no pair under {max_deg} deg")

    def _points(self, i: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """A fresh random subset of ``n_fine`` of view ``i``'s stored points: (points, valid, feats, indices)."""
        d = self.data
        nv = int(d["valid"][i].sum())
        # the stored sample puts the valid points first (padding repeats them at the end)
        if nv >= self.n_fine:
            sel = torch.randperm(nv, generator=gen)[: self.n_fine]
            v = torch.ones(self.n_fine, dtype=torch.bool)
        else:
            sel = torch.cat([torch.randperm(nv, generator=gen), torch.randint(nv, (self.n_fine - nv,), generator=gen)])
            v = torch.arange(self.n_fine) < nv
        return d["points"][i][sel], v, d["feats"][i][sel].float(), sel

    def samples(self, pairs: Sequence[tuple[int, int]], gen: torch.Generator) -> list[dict]:
        """Pair dicts for ``[(query view, reference view), ...]``; one batched FPS call for all of them."""
        from cogpose.geometry.pointcloud import farthest_point_sample

        d = self.data
        parts = [self._points(i, gen) for qr in pairs for i in qr]
        pts = torch.stack([p[0] for p in parts])
        val = torch.stack([p[1] for p in parts])
        fps = farthest_point_sample(pts, self.n_coarse, valid=val)
        out = []
        for k, (q, r) in enumerate(pairs):
            o: dict[str, Any] = {}
            for s, j in (("q", 2 * k), ("r", 2 * k + 1)):
                o[f"{s}_points"], o[f"{s}_valid"], o[f"{s}_feats"], sel = parts[j]
                o[f"{s}_coarse_idx"] = fps[j]
                if self.rolled and s == "q":
                    o["q_feats_rolled"] = torch.stack([c["feats"][q][sel] for c in self.rolled]).float()
                if self.stored_points:
                    i = q if s == "q" else r
                    o[f"{s}_stored_points"], o[f"{s}_stored_valid"] = d["points"][i], d["valid"][i]
                    o[f"{s}_sel"] = sel
            if self.targets is not None:
                o["T_q_r"] = self.targets[(int(q), int(r))].float()
            elif not self.ignore_poses:
                o["T_q_r"] = (d["pose"][q] @ torch.linalg.inv(d["pose"][r])).float()
            o["has_gt"] = torch.tensor(not self.ignore_poses or self.targets is not None)
            o["obj_id"] = d["obj_id"][q].clone()
            out.append(o)
        return out

    def sample(self, q: int, r: int, gen: torch.Generator) -> dict:
        """The pair dict of query view ``q`` and reference view ``r``."""
        return self.samples([(q, r)], gen)[0]

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        epoch = self.epoch if self.shuffle else 0
        rng = np.random.default_rng([self.seed & 0xFFFFFFFFFFFF, epoch, self.rank, 0x5CAC])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        chunk: list[tuple[int, int]] = []
        for i in range(self.pairs_per_epoch):
            q, r = self.draw(rng, epoch * self.pairs_per_epoch + i)
            if i % nw != wid:
                continue
            chunk.append((q, r))
            if len(chunk) == 16:
                yield from self.samples(chunk, gen)
                chunk = []
        if chunk:
            yield from self.samples(chunk, gen)


def view_records(
    items: Sequence[tuple[Any, np.ndarray, int, str]], backbone: torch.nn.Module, n_store: int = 1024,
    image_size: int = 224, seed: int = 0,
) -> dict:
    """The cache record (``points, valid, feats, pose, obj_id, name``, as :func:`load_view_cache` returns it, without
    ``meta``) of in-memory views: ``items`` = ``[(view, pose [4, 4], obj_id, name)]``, each view with ``rgb, depth,
    K, mask``; the same sampling and features as :func:`build_view_cache`."""
    if not items:
        raise InputError("view_records: no views given")
    rec = _ViewRecords(backbone, n_store, image_size, seed, batch_size=16)
    for view, pose, obj_id, name in items:
        rec.add(view, pose, obj_id, name)
    rec._flush()
    r = rec.rec
    return {"points": torch.stack(r["points"]), "valid": torch.stack(r["valid"]), "feats": torch.stack(r["feats"]),
            "pose": torch.stack(r["pose"]), "obj_id": torch.tensor(r["obj_id"], dtype=torch.int64), "name": list(r["name"])}  # fmt: skip
