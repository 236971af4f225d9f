"""Streaming training pairs from BOP-webdataset shards (real MegaPose-GSO / ShapeNetCore shards and ``cogpose synth``).

Shard format (``/work/shared/reference/bop_webdataset_format.md``): plain tars ``shard-XXXXXX.tar`` whose members
are grouped by ``KEY``: ``KEY.rgb.jpg|png`` (or ``KEY.gray.tiff``), ``KEY.depth.png`` (uint16,
``depth_mm = value * depth_scale``), ``KEY.camera.json``, ``KEY.gt.json``, ``KEY.gt_info.json``,
``KEY.mask_visib.json`` (``{"<instance index>": COCO RLE}``), optionally ``KEY.mask.json``.

:class:`ShardPairDataset` is an :class:`~torch.utils.data.IterableDataset` yielding the unbatched pair dict of
:func:`cogpose.data.sampling.make_pair_sample`: two views of the same object (same ``obj_id``, different
images), each back-projected, sampled to ``n_fine`` points (+ ``n_coarse`` FPS points) and cropped, with the GT
relative pose ``T_q_r = T_q_model @ inv(T_r_model)`` (reference camera -> query camera, mm).

Pairing in a stream: images are read shard by shard (tar members are read with ``webdataset``); every annotated
instance with ``visib_fract >= min_visib_fract`` and ``px_count_visib >= min_px_visib`` enters a buffer of the
last ``buffer_size`` images, indexed by ``obj_id``. When an instance arrives and the buffer already holds the same
object in another image, a pair is formed with a random such partner (query / reference order random); every
instance is used in at most ``max_uses`` pairs. Pairs go through a small shuffle buffer (``pair_buffer``) before
they are yielded. MegaPose shards contain several views of the same objects, ``cogpose synth`` writes the
``views_per_object`` views of an object consecutively, so both pair within a buffer.

Splitting (workers and DDP ranks): the shard list (after the data fraction) is put in an epoch-dependent order
that is the same for every participant, then split by rank (``rank`` / ``world_size`` arguments, else taken
from ``torch.distributed`` when it is initialised) and by DataLoader worker. When there are fewer shards than
ranks (or than a rank's workers) the participants read the same shards and keep every n-th image instead, so no
image is read twice in an epoch either way.

Data fraction (paper Sec. 5.4: 1%, 5%, ... of the training images): with at least ``min_shards_for_fraction``
selected shards, ``round(fraction * n_shards)`` whole shards are chosen (a permutation seeded with
``fraction_seed``, fixed across epochs and ranks); with fewer shards, images are kept when a stable hash of
their key falls below ``fraction``.

Robustness: a corrupted member, an incomplete sample or an unreadable / truncated shard is skipped with a warning
and counted in :attr:`ShardPairDataset.counters` (per process: with DataLoader workers each worker holds its own
counts; the warnings name the shard and key).
"""

from __future__ import annotations

import collections
import glob
import hashlib
import json
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from cogpose.errors import InputError

__all__ = [
    "mask_to_rle",
    "rle_to_mask",
    "expand_shards",
    "decode_sample",
    "iter_shard_samples",
    "ShardPairDataset",
    "RGB_KEYS",
    "candidate_instances",
    "decoded_view",
]

RGB_KEYS = ("rgb.jpg", "rgb.png", "rgb.jpeg", "gray.tiff", "gray.png")


# --------------------------------------------------------------------------------------------- RLE
def mask_to_rle(mask: np.ndarray) -> dict:
    """Compressed COCO RLE ``{"size": [H, W], "counts": str}`` of a bool mask ``[H, W]`` (pycocotools)."""
    from pycocotools import mask as cocomask

    rle = cocomask.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def rle_to_mask(rle: dict) -> np.ndarray:
    """Decode a COCO RLE (``counts`` a compressed string, or an uncompressed list of run lengths over the
    column-major image starting with a run of zeros) -> bool ``[H, W]``."""
    try:
        h, w = (int(x) for x in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"mask RLE: expected {{'size': [H, W], 'counts': ...}} ({exc})") from exc
    if isinstance(counts, list):
        runs = np.asarray(counts, dtype=np.int64)
        if runs.sum() != h * w or (runs < 0).any():
            raise InputError(f"mask RLE: run lengths sum to {int(runs.sum())}, expected H*W = {h * w}")
        vals = np.zeros(len(runs), dtype=bool)
        vals[1::2] = True
        return np.repeat(vals, runs).reshape(w, h).T.copy()
    from pycocotools import mask as cocomask

    c = counts.encode("ascii") if isinstance(counts, str) else counts
    return cocomask.decode({"size": [h, w], "counts": c}).astype(bool)


# --------------------------------------------------------------------------------------------- shard lists
def expand_shards(shards: str | Path | Sequence[str | Path]) -> list[str]:
    """Shard tar paths from folders (``shard-*.tar`` inside, else ``*.tar``), glob patterns or tar files;
    sorted, de-duplicated. Raises :class:`InputError` when nothing matches."""
    items = [shards] if isinstance(shards, (str, Path)) else list(shards)
    out: list[str] = []
    for it in items:
        s = str(it)
        p = Path(s)
        if p.is_dir():
            found = sorted(glob.glob(str(p / "shard-*.tar"))) or sorted(glob.glob(str(p / "*.tar")))
            if not found:
                raise InputError(f"shards: no shard-*.tar files in folder {p}")
            out += found
        elif any(ch in s for ch in "*?["):
            found = sorted(glob.glob(s))
            if not found:
                raise InputError(f"shards: pattern {s} matches no files")
            out += found
        elif p.is_file():
            out.append(s)
        else:
            raise InputError(f"shards: {s} is not a shard file, folder or glob pattern")
    return sorted(dict.fromkeys(out))


def _stable_unit(text: str) -> float:
    """A stable pseudo-random number in [0, 1) from a string (sha1)."""
    return int(hashlib.sha1(text.encode("utf-8")).hexdigest()[:12], 16) / float(16**12)


# --------------------------------------------------------------------------------------------- decoding
def _parse_key(key: str) -> tuple[int | None, int | None]:
    parts = Path(key).name.split("_")
    try:
        return int(parts[0]), int(parts[-1]) if len(parts) > 1 else None
    except ValueError:
        return None, None


def _json_member(sample: dict, name: str) -> Any:
    if name not in sample:
        raise InputError(f"member {name} is missing")
    try:
        return json.loads(sample[name])
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"member {name}: invalid JSON ({exc})") from exc


def parse_meta(sample: dict) -> dict:
    """Check a raw webdataset sample and parse its small JSON members.

    Returns ``{"K" [3, 3], "depth_scale", "gt": [{"obj_id", "T" [4, 4]}], "gt_info": list | None}``.
    Raises :class:`InputError` for a missing member or malformed annotation.
    """
    if not any(k in sample for k in RGB_KEYS):
        raise InputError("no colour member (rgb.jpg / rgb.png / gray.tiff)")
    if "depth.png" not in sample:
        raise InputError("member depth.png is missing")
    if "mask_visib.json" not in sample:
        raise InputError("member mask_visib.json is missing")
    cam = _json_member(sample, "camera.json")
    try:
        K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        depth_scale = float(cam["depth_scale"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"camera.json: needs cam_K [9] and depth_scale ({exc})") from exc
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not depth_scale > 0:
        raise InputError("camera.json: non-finite / non-positive intrinsics or depth_scale")
    gts = _json_member(sample, "gt.json")
    if not isinstance(gts, list):
        raise InputError("gt.json: expected a list of instances")
    gt = []
    for i, g in enumerate(gts):
        try:
            T = np.eye(4)
            T[:3, :3] = np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
            T[:3, 3] = np.asarray(g["cam_t_m2c"], dtype=np.float64).reshape(3)
            gt.append({"obj_id": int(g["obj_id"]), "T": T})
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"gt.json: instance {i} needs obj_id, cam_R_m2c [9], cam_t_m2c [3] ({exc})") from exc
    info = None
    if "gt_info.json" in sample:
        info = _json_member(sample, "gt_info.json")
        if not isinstance(info, list) or len(info) != len(gt):
            raise InputError("gt_info.json: expected one entry per gt.json instance")
    return {"K": K, "depth_scale": depth_scale, "gt": gt, "gt_info": info}


def _decode_images(sample: dict, depth_scale: float) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    rgb = None
    for k in RGB_KEYS:
        if k in sample:
            buf = np.frombuffer(sample[k], dtype=np.uint8)
            if k.startswith("gray"):
                g = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
                rgb = None if g is None else np.repeat(g[:, :, None], 3, axis=2)
            else:
                bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
                rgb = None if bgr is None else np.ascontiguousarray(bgr[:, :, ::-1])
            if rgb is None:
                raise InputError(f"member {k}: cannot decode the image")
            break
    raw = cv2.imdecode(np.frombuffer(sample["depth.png"], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("member depth.png: cannot decode the image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(f"member depth.png: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
    if raw.shape != rgb.shape[:2]:
        raise InputError(f"depth.png {raw.shape} and the colour image {rgb.shape[:2]} differ in size")
    return rgb, raw.astype(np.float32) * np.float32(depth_scale)


def decode_sample(sample: dict, meta: dict | None = None) -> dict:
    """Fully decode a raw webdataset sample (dict of member bytes).

    Returns ``{"key", "rgb" [H, W, 3] uint8, "depth" [H, W] float32 mm, "K" [3, 3], "gt": [{"obj_id",
    "T" [4, 4]}], "gt_info", "mask_visib": {index: bool [H, W]}}``. Raises :class:`InputError` when corrupt.
    """
    meta = parse_meta(sample) if meta is None else meta
    rgb, depth = _decode_images(sample, meta["depth_scale"])
    rles = _json_member(sample, "mask_visib.json")
    if not isinstance(rles, dict):
        raise InputError("mask_visib.json: expected {instance index: RLE}")
    masks = {}
    for k, rle in rles.items():
        m = rle_to_mask(rle)
        if m.shape != depth.shape:
            raise InputError(f"mask_visib.json: mask {k} has size {m.shape}, the image {depth.shape}")
        masks[int(k)] = m
    return {"key": sample.get("__key__", ""), **meta, "rgb": rgb, "depth": depth, "mask_visib": masks}


class _Counting:
    """webdataset exception handler that warns, counts and continues."""

    def __init__(self, counters: collections.Counter, what: str):
        self.counters = counters
        self.what = what

    def __call__(self, exn: Exception) -> bool:
        self.counters[self.what] += 1
        warnings.warn(f"shards: skipped unreadable data ({type(exn).__name__}: {exn}) [{self.what} #{self.counters[self.what]}]", stacklevel=2)
        return True


def _rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle (degrees) of the relative rotation ``R_a R_b^T`` of two model -> camera rotations."""
    from cogpose.geometry.transforms import rotation_angle_deg

    return float(rotation_angle_deg(np.asarray(R_a, dtype=np.float64) @ np.asarray(R_b, dtype=np.float64).T))


def iter_shard_samples(urls: Iterable[str], counters: collections.Counter | None = None) -> Iterator[dict]:
    """Raw samples (``{"__key__", "__url__", "<suffix>": bytes}``) of the tar shards ``urls`` in order; read
    errors are warned about, counted in ``counters["read_errors"]`` and skipped."""
    from webdataset.tariterators import tarfile_samples

    counters = collections.Counter() if counters is None else counters
    handler = _Counting(counters, "read_errors")
    for url in urls:  # one shard at a time so an unreadable shard cannot take the others down
        yield from tarfile_samples([{"url": url}], handler=handler)


def candidate_instances(meta: dict, min_visib_fract: float, min_px_visib: int) -> list[int]:
    """Indices of the instances of a parsed sample (:func:`parse_meta`) visible enough to be used as views:
    ``visib_fract >= min_visib_fract`` and ``px_count_visib >= min_px_visib`` (all of them without
    ``gt_info``; an entry that cannot be read is left out)."""
    out = []
    for i, _g in enumerate(meta["gt"]):
        if meta["gt_info"] is not None:
            gi = meta["gt_info"][i]
            try:
                if float(gi.get("visib_fract", 1.0)) < min_visib_fract:
                    continue
                if int(gi.get("px_count_visib", min_px_visib)) < min_px_visib:
                    continue
            except (TypeError, ValueError, AttributeError):
                continue
        out.append(i)
    return out


def decoded_view(d: dict, inst: int, min_points: int) -> Any:
    """Instance ``inst`` of a decoded sample (:func:`decode_sample`) as an :class:`~cogpose.data.views.RGBDView`
    with its GT pose, or ``None`` when it has no visible mask or fewer than ``min_points`` valid depth pixels in
    it. The view shares the sample's arrays (no copies)."""
    from cogpose.data.views import RGBDView

    mask = d["mask_visib"].get(inst)
    if mask is None or int((mask & (d["depth"] > 0)).sum()) < min_points:
        return None
    scene_id, im_id = _parse_key(d["key"])
    g = d["gt"][inst]
    return RGBDView(
        rgb=d["rgb"], depth=d["depth"], K=d["K"], mask=mask, pose=g["T"], obj_id=g["obj_id"],
        scene_id=scene_id, im_id=im_id, gt_id=inst, name=f"{d['key']}/{inst}",
    )


# --------------------------------------------------------------------------------------------- dataset
class ShardPairDataset(IterableDataset):
    """Training pairs streamed from BOP-webdataset shards (see the module docstring).

    Args:
        shards: folder(s), glob pattern(s) or tar file(s).
        fraction: data fraction in (0, 1].
        n_fine, n_coarse, image_size: sampling / crop sizes (paper: 1024 / 256, 224 crops).
        seed: randomness of the pairing and point sampling (with ``epoch`` and the worker id).
        epoch: epoch number (also via :meth:`set_epoch`); changes the shard order and the pairing.
        shuffle: shuffle shard order and pairs (False: shards in sorted order, pairs as formed).
        rank, world_size: DDP position; ``None`` -> ``torch.distributed`` when initialised, else 0 / 1.
        buffer_size: images kept for pairing (raw bytes, ~0.3 MB each at 640x480).
        min_visib_fract, min_px_visib: instance filter (from ``gt_info``); min_points: minimum valid depth
            points inside a mask.
        max_uses: pairs per instance at most.
        pair_buffer: size of the pair shuffle buffer (0: none).
        repeat: loop over epochs forever (epoch increments at each pass).
        fraction_seed: seed of the shard subset for ``fraction`` (keep it equal on all ranks).
        min_shards_for_fraction: below this many selected shards the fraction is applied to images.
    """

    def __init__(
        self,
        shards: str | Path | Sequence[str | Path],
        fraction: float = 1.0,
        n_fine: int = 1024,
        n_coarse: int = 256,
        image_size: int = 224,
        seed: int = 0,
        epoch: int = 0,
        shuffle: bool = True,
        rank: int | None = None,
        world_size: int | None = None,
        buffer_size: int = 500,
        min_visib_fract: float = 0.3,
        min_px_visib: int = 200,
        min_points: int = 64,
        max_uses: int = 2,
        pair_buffer: int = 32,
        repeat: bool = False,
        fraction_seed: int = 0,
        min_shards_for_fraction: int = 4,
        max_rotation_deg: float | None = None,
        return_views: bool = False,
    ):
        super().__init__()
        if not 0.0 < float(fraction) <= 1.0:
            raise InputError(f"fraction: must be in (0, 1], got {fraction}")
        if n_coarse > n_fine or n_coarse < 1:
            raise InputError(f"n_coarse: must be in [1, n_fine={n_fine}], got {n_coarse}")
        self.urls = expand_shards(shards)
        self.fraction = float(fraction)
        self.n_fine, self.n_coarse, self.image_size = int(n_fine), int(n_coarse), int(image_size)
        self.seed, self.epoch, self.shuffle = int(seed), int(epoch), bool(shuffle)
        self._rank, self._world = rank, world_size
        self.buffer_size = max(int(buffer_size), 2)
        self.min_visib_fract, self.min_px_visib, self.min_points = float(min_visib_fract), int(min_px_visib), int(min_points)
        self.max_uses = max(int(max_uses), 1)
        self.pair_buffer = int(pair_buffer) if shuffle else 0
        self.repeat = bool(repeat)
        self.fraction_seed = int(fraction_seed)
        self.min_shards_for_fraction = int(min_shards_for_fraction)
        # curriculum option: only pair views whose GT relative rotation is at most this angle (None = any)
        self.max_rotation_deg = None if max_rotation_deg is None else float(max_rotation_deg)
        # yield {"query": RGBDView, "reference": RGBDView} instead of network inputs (to run other methods)
        self.return_views = bool(return_views)
        self.counters: collections.Counter = collections.Counter()
        self.selected_urls, self.image_fraction = self._select_fraction()

    # ------------------------------------------------------------------ configuration
    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _select_fraction(self) -> tuple[list[str], float]:
        n = len(self.urls)
        if self.fraction >= 1.0:
            return list(self.urls), 1.0
        k = int(round(self.fraction * n))
        if k >= self.min_shards_for_fraction:
            perm = np.random.default_rng([self.fraction_seed, 0xF4AC]).permutation(n)
            return [self.urls[i] for i in sorted(perm[:k])], 1.0
        return list(self.urls), self.fraction

    def _dist(self) -> tuple[int, int]:
        rank, world = self._rank, self._world
        if rank is None or world is None:
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                r, w = torch.distributed.get_rank(), torch.distributed.get_world_size()
            else:
                r, w = 0, 1
            rank = r if rank is None else rank
            world = w if world is None else world
        if not 0 <= rank < world:
            raise InputError(f"rank: {rank} is not in [0, world_size={world})")
        return int(rank), int(world)

    def assignment(self, epoch: int, worker: int = 0, num_workers: int = 1) -> tuple[list[str], int, int]:
        """``(urls, slot, n_slots)`` read by one participant: it reads ``urls`` in that order and keeps the
        images whose running index ``i`` satisfies ``i % n_slots == slot``."""
        rank, world = self._dist()
        urls = list(self.selected_urls)
        if self.shuffle:
            order = np.random.default_rng([0x5EED, int(epoch)]).permutation(len(urls))
            urls = [urls[i] for i in order]
        if len(urls) >= world:
            mine = urls[rank::world]
            if len(mine) >= num_workers:
                return mine[worker::num_workers], 0, 1
            return mine, worker, num_workers
        return urls, rank * num_workers + worker, world * num_workers

    # ------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        epoch = self.epoch
        while True:
            yield from self._epoch(epoch, wid, nw)
            if not self.repeat:
                return
            epoch += 1

    def _candidates(self, meta: dict) -> list[int]:
        return candidate_instances(meta, self.min_visib_fract, self.min_px_visib)

    def _partners(self, by_obj: dict, uses: collections.Counter, images: dict, uid: str, meta: dict,
                  inst: int) -> list[tuple[str, int]]:
        """The buffered instances ``(uid, inst)`` that may pair with instance ``inst`` of image ``uid``: the same
        object in another image, used fewer than ``max_uses`` times, within ``max_rotation_deg`` when set."""
        obj = meta["gt"][inst]["obj_id"]
        partners = [p for p in by_obj.get(obj, []) if p[0] != uid and uses[p] < self.max_uses]
        if self.max_rotation_deg is not None and partners:
            R_a = np.asarray(meta["gt"][inst]["T"])[:3, :3]
            partners = [
                p for p in partners
                if _rotation_angle_deg(R_a, np.asarray(images[p[0]]["meta"]["gt"][p[1]]["T"])[:3, :3])
                <= self.max_rotation_deg
            ]
        return partners

    def _epoch(self, epoch: int, wid: int, nw: int) -> Iterator[dict]:
        from cogpose.data.sampling import make_pair_sample

        rank, _ = self._dist()
        rng = np.random.default_rng([self.seed & 0xFFFFFFFFFFFF, epoch, rank, wid])
        gen = torch.Generator()
        gen.manual_seed(int(rng.integers(2**62)))
        urls, slot, n_slots = self.assignment(epoch, wid, nw)
        images: collections.OrderedDict[str, dict] = collections.OrderedDict()  # uid -> record
        by_obj: dict[int, list[tuple[str, int]]] = collections.defaultdict(list)
        uses: collections.Counter = collections.Counter()
        decoded: collections.OrderedDict[str, dict] = collections.OrderedDict()
        pending: list[dict] = []

        def get_decoded(uid: str) -> dict | None:
            if uid in decoded:
                decoded.move_to_end(uid)
                return decoded[uid]
            rec = images.get(uid)
            if rec is None:
                return None
            try:
                d = decode_sample(rec["sample"], rec["meta"])
            except InputError as exc:
                self._bad(rec["sample"], exc)
                drop(uid)
                return None
            decoded[uid] = d
            while len(decoded) > 8:
                decoded.popitem(last=False)
            return d

        def drop(uid: str) -> None:
            rec = images.pop(uid, None)
            decoded.pop(uid, None)
            if rec is None:
                return
            for inst in rec["cands"]:
                lst = by_obj.get(rec["meta"]["gt"][inst]["obj_id"])
                if lst is not None and (uid, inst) in lst:
                    lst.remove((uid, inst))

        def view(uid: str, inst: int) -> Any:
            d = get_decoded(uid)
            if d is None:
                return None
            v = decoded_view(d, inst, self.min_points)
            if v is None:
                self.counters["skipped_views"] += 1
            return v

        index = -1
        for sample in iter_shard_samples(urls, self.counters):
            index += 1
            if index % n_slots != slot:
                continue
            key = str(sample.get("__key__", ""))
            uid = f"{sample.get('__url__', '')}::{key}"
            if self.image_fraction < 1.0 and _stable_unit(key) >= self.image_fraction:
                continue
            try:
                meta = parse_meta(sample)
            except InputError as exc:
                self._bad(sample, exc)
                continue
            self.counters["images"] += 1
            cands = self._candidates(meta)
            if not cands:
                continue
            images[uid] = {"sample": sample, "meta": meta, "cands": []}
            failed = False
            order = rng.permutation(len(cands)) if self.shuffle else range(len(cands))
            for j in order:
                inst = cands[int(j)]
                partners = self._partners(by_obj, uses, images, uid, meta, inst)
                if not partners:
                    continue
                a, b = (uid, inst), partners[int(rng.integers(len(partners)))]
                if rng.random() < 0.5:
                    a, b = b, a
                vq, vr = view(*a), view(*b)
                if uid not in images:  # the new image failed to decode (already counted)
                    failed = True
                    break
                if vq is None or vr is None:
                    continue
                try:
                    if self.return_views:
                        pair = {"query": vq, "reference": vr}
                    else:
                        pair = make_pair_sample(vq, vr, self.n_fine, self.n_coarse, self.image_size, generator=gen)
                except InputError as exc:
                    self.counters["skipped_pairs"] += 1
                    warnings.warn(f"shards: pair {vq.name} / {vr.name} skipped ({exc})", stacklevel=2)
                    continue
                uses[a] += 1
                uses[b] += 1
                self.counters["pairs"] += 1
                if self.pair_buffer > 0:
                    pending.append(pair)
                    if len(pending) >= self.pair_buffer:
                        yield pending.pop(int(rng.integers(len(pending))))
                else:
                    yield pair
            if failed:
                continue
            images[uid]["cands"] = cands
            for inst in cands:
                by_obj[meta["gt"][inst]["obj_id"]].append((uid, inst))
            while len(images) > self.buffer_size:
                drop(next(iter(images)))
        while pending:
            yield pending.pop(int(rng.integers(len(pending))))

    def _bad(self, sample: dict, exc: Exception) -> None:
        self.counters["bad_samples"] += 1
        warnings.warn(
            f"shards: skipped corrupted sample {sample.get('__url__', '?')}::{sample.get('__key__', '?')} ({exc}) "
            f"[bad sample #{self.counters['bad_samples']}]",
            stacklevel=3,
        )
