"""Deterministic, resumable training data streams over BOP-webdataset shard folders.

A run reads pairs from any number of shard folders (real MegaPose-GSO / ShapeNetCore shards or ``cogpose synth``
output), mixed with optional weights, each restricted to a data fraction. The stream of one rank in one epoch is
a pure function of ``(seed, epoch, rank, world_size)``:

* the :class:`torch.utils.data.DataLoader` gets its own ``torch.Generator`` seeded from those numbers, which fixes
  the seeds of its workers (python ``random``, numpy and torch are re-seeded in each worker by PyTorch);
* the source mixing draws from its own ``random.Random`` with the same seed, per worker;
* with ``num_workers=0`` the data code runs in the main process under an RNG *sandbox* (the global RNG states are
  swapped for the stream's own around every ``next``), so the data stream never perturbs — and is never perturbed
  by — the model's random numbers.

Hence a run can resume mid-epoch by re-creating the epoch's stream and skipping the batches already consumed
(recorded in the checkpoint), and the batches that follow are exactly those the uninterrupted run would have seen.
"""

from __future__ import annotations

import inspect
import random
import warnings
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from cogpose.errors import InputError


def stream_seed(seed: int, epoch: int, rank: int, salt: int = 0) -> int:
    """A 63-bit seed for one (seed, epoch, rank) stream (SplitMix-style mixing, stable across platforms)."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(epoch) * 0xBF58476D1CE4E5B9 + int(rank) * 0x94D049BB133111EB + salt) & (
        (1 << 64) - 1
    )
    x ^= x >> 31
    x = (x * 0xD6E8FEB86659FD93) & ((1 << 64) - 1)
    x ^= x >> 29
    return int(x & ((1 << 63) - 1))


def parse_sources(spec: Any, name: str = "data.train") -> list[dict[str, Any]]:
    """Normalise a sources spec to ``[{"path": Path, "weight": float, "fraction": float | None}, ...]``.

    Accepts a string, a list of strings, or a list of mappings with ``path`` and optional ``weight`` /
    ``fraction`` (a per-source data fraction overriding the global one).
    """
    if spec is None or spec == "" or spec == []:
        return []
    if isinstance(spec, (str, Path)):
        spec = [spec]
    if not isinstance(spec, Sequence):
        raise InputError(f"{name}: expected a shard folder or a list of them, got {type(spec).__name__}")
    out = []
    for i, item in enumerate(spec):
        if isinstance(item, (str, Path)):
            item = {"path": item}
        if not isinstance(item, Mapping) or "path" not in item:
            raise InputError(f"{name}[{i}]: expected a path or a mapping with 'path' (and optional 'weight')")
        path = Path(str(item["path"])).expanduser()
        if not path.exists():
            raise InputError(f"{name}[{i}]: shard folder '{path}' does not exist")
        weight = float(item.get("weight", 1.0))
        if not weight > 0:
            raise InputError(f"{name}[{i}]: weight must be > 0, got {weight}")
        frac = item.get("fraction")
        out.append({"path": path, "weight": weight, "fraction": None if frac is None else float(frac)})
    return out


def _accepted_kwargs(factory: Any, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The subset of ``kwargs`` that ``factory`` accepts (all of them when it takes ``**kwargs``)."""
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):  # pragma: no cover - builtins
        return dict(kwargs)
    params = sig.parameters
    if any(p.kind == inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(kwargs)
    return {k: v for k, v in kwargs.items() if k in params}


def make_shard_dataset(
    path: Path,
    *,
    fraction: float,
    rank: int,
    world_size: int,
    seed: int,
    epoch: int,
    shuffle: bool,
    reader: Mapping[str, Any] | None = None,
) -> IterableDataset:
    """One :class:`cogpose.data.shards.ShardPairDataset` over ``path`` split for ``rank`` of ``world_size``."""
    from cogpose.data.shards import ShardPairDataset

    kwargs = {
        "fraction": fraction,
        "rank": rank,
        "world_size": world_size,
        "seed": seed,
        "epoch": epoch,
        "shuffle": shuffle,
        **dict(reader or {}),
    }
    ds = ShardPairDataset(path, **_accepted_kwargs(ShardPairDataset, kwargs))
    if hasattr(ds, "set_epoch"):
        ds.set_epoch(epoch)
    return ds


class MixedPairs(IterableDataset):
    """Interleave several pair streams, drawing the next source with probability proportional to its weight.

    ``stop="first"`` ends the epoch when any source runs dry (the mixture keeps its proportions);
    ``stop="all"`` drops exhausted sources and goes on until every source is exhausted (all data once).
    """

    def __init__(self, datasets: Sequence[IterableDataset], weights: Sequence[float], seed: int, stop: str = "all"):
        if len(datasets) != len(weights) or not datasets:
            raise InputError("data.train: need one weight per shard folder")
        if stop not in ("first", "all"):
            raise InputError(f"data.mix_stop: '{stop}' is not 'first' or 'all'")
        self.datasets = list(datasets)
        self.weights = [float(w) for w in weights]
        self.seed = int(seed)
        self.stop = stop

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        wid = info.id if info is not None else 0
        rng = random.Random(stream_seed(self.seed, 0, wid, salt=7))
        iters = [iter(d) for d in self.datasets]
        weights = list(self.weights)
        alive = list(range(len(iters)))
        while alive:
            i = rng.choices(alive, weights=[weights[j] for j in alive])[0]
            try:
                yield next(iters[i])
            except StopIteration:
                if self.stop == "first":
                    return
                alive.remove(i)

    def __len__(self) -> int:
        lens = [len(d) for d in self.datasets]  # type: ignore[arg-type]
        return sum(lens)


class RNGSandbox:
    """Iterate ``it`` under private python/numpy/torch RNG states (seeded once), leaving the global ones alone."""

    def __init__(self, it: Iterator, seed: int):
        self.it = it
        saved = _get_rng()
        random.seed(seed)
        np.random.seed(seed % (2**32))
        torch.manual_seed(seed)
        self.state = _get_rng()
        _set_rng(saved)

    def __iter__(self) -> "RNGSandbox":
        return self

    def __next__(self) -> Any:
        saved = _get_rng()
        _set_rng(self.state)
        try:
            return next(self.it)
        finally:
            self.state = _get_rng()
            _set_rng(saved)


def _get_rng() -> tuple:
    return random.getstate(), np.random.get_state(), torch.get_rng_state()


def _set_rng(state: tuple) -> None:
    random.setstate(state[0])
    np.random.set_state(state[1])
    torch.set_rng_state(state[2])


class PairStream:
    """Per-rank, per-epoch batches of collated pair dicts from the configured shard folders.

    ``cfg`` is the ``data`` section of the run config (``train``/``val`` sources, ``fraction``, ``num_workers``,
    ``reader`` options passed to ``ShardPairDataset``, ``mix_stop``, ``shuffle``).
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        split: str,
        batch_size: int,
        rank: int = 0,
        world_size: int = 1,
        seed: int = 0,
        pin_memory: bool = False,
        backbone_name: str = "xfeat_mnv2",
    ):
        self.cfg = dict(cfg)
        self.backbone_name = str(backbone_name)
        self._cache_data: dict | None = None
        self._rolled_data: list[dict] = []
        self.split = split
        self.sources = parse_sources(self.cfg.get(split), name=f"data.{split}")
        if split == "train" and not self.sources:
            raise InputError("data.train: no shard folder given (set data.train=[path, ...] in the config)")
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise InputError(f"batch size must be >= 1, got {batch_size}")
        self.rank, self.world_size, self.seed = int(rank), int(world_size), int(seed)
        self.pin_memory = pin_memory
        self.fraction = float(self.cfg.get("fraction", 1.0))
        if not 0.0 < self.fraction <= 1.0:
            raise InputError(f"data.fraction: must be in (0, 1], got {self.fraction}")
        self.num_workers = int(self.cfg.get("num_workers", 0))

    def _cached_dataset(self, epoch: int) -> IterableDataset:
        """``data.cache.enabled``: pairs from the per-view caches of the sources (:mod:`cogpose.data.view_cache`)."""
        from cogpose.data.view_cache import CachedPairDataset, cache_dir_for, load_view_cache, rolled_name

        c = dict(self.cfg.get("cache") or {})
        reader = dict(self.cfg.get("reader") or {})
        if self._cache_data is None:
            folders = []
            for s in self.sources:
                # a source may be a cache folder itself (cache_meta.json), as `cogpose adapt` passes them
                folder = s["path"] if (s["path"] / "cache_meta.json").is_file() else cache_dir_for(s["path"], self.backbone_name)
                if not folder.is_dir():
                    raise InputError(
                        f"data.{self.split}: no view cache at {folder}; build it with "
                        f"`cogpose cache-views {s['path']} --backbone {self.backbone_name}`"
                    )
                folders.append(folder)
            self._cache_data = load_view_cache(folders)
            K = int(c.get("inplane", 1) or 1)
            # the in-plane rotation search's caches beside each folder: cache_<backbone>+rollDDD (cache-views --roll)
            for k in range(1, K):
                deg = 360.0 * k / K
                rolled = [f.parent / f"cache_{rolled_name(self.backbone_name, deg)}" for f in folders]
                for f, s in zip(rolled, self.sources):
                    if not (f / "cache_meta.json").is_file():
                        raise InputError(f"data.cache.inplane={K}: no view cache at {f}; build it with `cogpose "
                                         f"cache-views {s['path']} --backbone {self.backbone_name} --roll {deg:g}`")
                self._rolled_data.append(load_view_cache(rolled))
        train = self.split == "train"
        ds = CachedPairDataset(
            self._cache_data,
            n_fine=int(reader.get("n_fine", 1024)),
            n_coarse=int(reader.get("n_coarse", 256)),
            pairs_per_epoch=int(c.get("pairs_per_epoch", 4000) if train else c.get("val_pairs", 200)),
            seed=stream_seed(self.seed, epoch, self.rank) if train else 0,
            epoch=epoch if train else 0,
            rank=self.rank,
            world_size=self.world_size,
            bin_weights=c.get("bin_weights", (1, 1, 1, 1, 1)),
            max_rotation_deg=float(c.get("max_rotation_deg", 180.0)) if train else 180.0,
            curriculum=c.get("curriculum") if train else None,
            shuffle=train,
            ignore_poses=bool(c.get("ignore_poses", False)) and train,
            max_index_gap=int(c.get("max_index_gap", 0) or 0) if train and c.get("ignore_poses") else 0,
            targets=(c.get("pose_graph") or None) if train and c.get("ignore_poses") else None,
            stored_points=bool(c.get("stored_points", False)),
            rolled=self._rolled_data,
        )
        return ds

    def dataset(self, epoch: int) -> IterableDataset:
        if (self.cfg.get("cache") or {}).get("enabled"):
            return self._cached_dataset(epoch)
        seed = stream_seed(self.seed, epoch, self.rank)
        shuffle = bool(self.cfg.get("shuffle", True)) and self.split == "train"
        frac_default = self.fraction if self.split == "train" else 1.0
        parts = [
            make_shard_dataset(
                s["path"],
                fraction=s["fraction"] if s["fraction"] is not None else frac_default,
                rank=self.rank,
                world_size=self.world_size,
                seed=seed,
                epoch=epoch,
                shuffle=shuffle,
                reader=self.cfg.get("reader"),
            )
            for s in self.sources
        ]
        if len(parts) == 1:
            return parts[0]
        return MixedPairs(parts, [s["weight"] for s in self.sources], seed, stop=str(self.cfg.get("mix_stop", "all")))

    def loader(self, epoch: int) -> DataLoader:
        seed = stream_seed(self.seed, epoch, self.rank)
        g = torch.Generator()
        g.manual_seed(seed)
        nw = self.num_workers
        return DataLoader(
            self.dataset(epoch),
            batch_size=self.batch_size,
            num_workers=nw,
            drop_last=self.split == "train",
            generator=g,
            pin_memory=self.pin_memory,
            persistent_workers=False,
            prefetch_factor=int(self.cfg.get("prefetch_factor", 2)) if nw > 0 else None,
        )

    def epoch_batches(self, epoch: int, skip: int = 0) -> Iterator[dict]:
        """The batches of ``epoch`` for this rank, after skipping the first ``skip`` (resume)."""
        it: Iterator = iter(self.loader(epoch))
        if self.num_workers == 0:
            it = RNGSandbox(it, stream_seed(self.seed, epoch, self.rank, salt=11))
        for i in range(skip):
            try:
                next(it)
            except StopIteration:
                warnings.warn(
                    f"data.{self.split}: epoch {epoch} has only {i} batches but the checkpoint consumed {skip}; "
                    "starting the next epoch",
                    stacklevel=2,
                )
                return
        yield from it

    def length(self) -> int | None:
        """Batches per epoch for this rank when the reader knows its length, else ``None``."""
        try:
            n = len(self.dataset(0))  # type: ignore[arg-type]
        except TypeError:
            return None
        return n // self.batch_size
