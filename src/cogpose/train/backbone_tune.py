"""Fine-tuning the late layers of the ``xfeat_mnv2`` backbone on rendered view pairs, from cached early activations.

The frozen backbone describes one surface point differently in two views far apart. Here its late layers
(:meth:`cogpose.features.xfeat_mnv2.XFeatMNv2Backbone.late`: XFeat's ``block4`` / ``block5`` / fusion and MobileNetV2's
blocks 7 .. 13, 1.05 M parameters) are trained with the multi-positive InfoNCE of
:func:`cogpose.train.descriptor.infonce_loss` on the GT correspondences of view pairs, wide bins weighted up. The
early layers stay frozen, so their activations are computed once per view (:func:`build_activation_cache`, beside
the view cache: ``SHARDS/acts_xfeat_mnv2/shard-XXXXXX.pt``, float16) and a step runs only the late layers on the
cached crops (no image decoding). What this keeps and loses is the view cache's trade (its module docstring): the
colour jitter is the one of the render; here also the crop (no new scale / shift per step).

Choices where the feature-learning literature leaves room, and why: the backbone stays in eval mode (BatchNorm
running statistics frozen, as is usual when fine-tuning with small batches: 2 x ``batch_pairs`` crops a step);
the output is the backbone's own (each part unit-normalised, cosine = mean of the part cosines), so step 0 is the
frozen backbone exactly and the shipped pipeline can use the result unchanged (``finetuned=FILE``).

The job checkpoints every ``ckpt_every`` steps to ``OUT/state.pt`` (late weights, optimiser, step, best) and
resumes from it; ``OUT/metrics.jsonl`` gets one line per logged step and one per validation (the feature yardstick of
:mod:`cogpose.eval.feature_match` on fixed held-out pairs, step 0 = the frozen backbone); ``OUT/backbone.pt`` is the
weights file of the best validation so far (mean share over the two widest bins)::

    python -m cogpose.train.backbone_tune --config configs/backbone/xfeat_mnv2_tune.yaml [key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.train.descriptor import InfoNCERecipe

__all__ = ["BackboneTuneConfig", "build_activation_cache", "load_activation_cache", "train_backbone", "main"]

ACTS_VERSION = 1


def acts_dir_for(shard_dir: str | Path) -> Path:
    """Default activation cache folder of a shard folder: ``SHARDS/acts_xfeat_mnv2``."""
    return Path(shard_dir) / "acts_xfeat_mnv2"


def build_activation_cache(
    shard_dir: str | Path, view_cache: str | Path, backbone: torch.nn.Module | None = None, out: str | Path | None = None,
    batch_size: int = 16, progress: bool = True,
) -> Path:
    """Early activations (:meth:`~cogpose.features.xfeat_mnv2.XFeatMNv2Backbone.early`) of every view of the view
    cache ``view_cache`` of ``shard_dir``, one file per shard (``OUT/shard-XXXXXX.pt``: ``xfeat [V, 64, s, s]``,
    ``mnv2 [V, 32, s, s]`` float16, ``uv [V, n_store, 2]`` crop pixels of the cached points, ``name``), written
    atomically; shards already written are skipped (resume). The views are read again from the shards with the
    cache's own sampling; a view whose points differ from the cache's is an error (another render or sampling)."""
    from cogpose.data.view_cache import _missing_targets, cache_shard_views, view_crop
    from cogpose.train.descriptor import save_state

    shard_dir, view_cache = Path(shard_dir), Path(view_cache)
    meta_p = view_cache / "cache_meta.json"
    if not meta_p.is_file():
        raise InputError(f"view cache {view_cache}: no cache_meta.json (build it with `cogpose cache-views`)")
    meta = json.loads(meta_p.read_text())
    if meta.get("backbone") != "xfeat_mnv2":
        raise InputError(f"view cache {view_cache}: backbone {meta.get('backbone')!r}, the activations are xfeat_mnv2's")
    if backbone is None:
        from cogpose.features import build_backbone

        backbone = build_backbone("xfeat_mnv2")
    out = Path(out) if out is not None else acts_dir_for(shard_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = {"version": ACTS_VERSION, "view_cache": meta}
    mp = out / "acts_meta.json"
    if mp.is_file() and json.loads(mp.read_text()) != params:
        raise InputError(f"activation cache {out}: built from another view cache ({mp}); remove it or pass another out")
    mp.write_text(json.dumps(params, indent=1))
    files = sorted(view_cache.glob("shard-*.pt"))
    if not files:
        raise InputError(f"view cache {view_cache}: no shard-*.pt files")
    for f, target in _missing_targets([(f, out / f.name) for f in files], f"activations {shard_dir.name}", "shard", progress):
        tar = shard_dir / (f.stem + ".tar")
        if not tar.is_file():
            raise InputError(f"activation cache: shard {tar} of the view cache {f} not found")
        rec = torch.load(f, map_location="cpu", weights_only=False)
        crops: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for i, view in cache_shard_views(rec, range(len(rec["name"])), tar).items():
            sub, crop, uv = view_crop(view, rec["name"][i], meta["n_store"], meta["image_size"], meta["seed"])
            if not torch.equal(sub.points.float(), rec["points"][i]):
                raise InputError(f"activation cache: view {rec['name'][i]} of {tar} has other points than the view "
                                 f"cache {f} (another render or sampling); rebuild the view cache")  # fmt: skip
            crops[i] = (crop, uv)
        xs, ms, uvs = [], [], []
        with torch.inference_mode():
            for s in range(0, len(crops), batch_size):
                idx = list(range(s, min(s + batch_size, len(crops))))
                a = backbone.early(torch.from_numpy(np.stack([crops[i][0] for i in idx])))
                xs.append(a["xfeat"].to(torch.float16))
                ms.append(a["mnv2"].to(torch.float16))
                uvs.extend(torch.from_numpy(crops[i][1]).float() for i in idx)
        n = len(rec["name"])
        obj = {"name": list(rec["name"]),
               "xfeat": torch.cat(xs) if xs else torch.zeros(0, 64, 1, 1, dtype=torch.float16),
               "mnv2": torch.cat(ms) if ms else torch.zeros(0, 32, 1, 1, dtype=torch.float16),
               "uv": torch.stack(uvs) if n else torch.zeros(0, int(meta["n_store"]), 2),
               "image_size": int(meta["image_size"])}  # fmt: skip
        save_state(obj, target)
    return out


def load_activation_cache(acts: str | Path | Sequence[str | Path], names: Sequence[str]) -> dict:
    """The activation caches ``acts`` concatenated (``xfeat``, ``mnv2``, ``uv``, ``image_size``), checked to hold
    exactly the views ``names`` (of the matching :func:`cogpose.data.view_cache.load_view_cache`) in that order."""
    folders = [acts] if isinstance(acts, (str, Path)) else list(acts)
    parts = []
    for folder in folders:
        files = sorted(Path(folder).glob("shard-*.pt"))
        if not files:
            raise InputError(f"activation cache {folder}: no shard-*.pt files (build it: python -m "
                             "cogpose.train.backbone_tune --build-only)")  # fmt: skip
        parts += [torch.load(f, map_location="cpu", weights_only=False) for f in files]
    got = [n for p in parts for n in p["name"]]
    if got != list(names):
        raise InputError(f"activation cache {folders}: its {len(got)} views are not the view cache's {len(names)} "
                         "(rebuild it after the view cache changed)")  # fmt: skip
    return {"xfeat": torch.cat([p["xfeat"] for p in parts]), "mnv2": torch.cat([p["mnv2"] for p in parts]),
            "uv": torch.cat([p["uv"] for p in parts]), "image_size": int(parts[0]["image_size"])}  # fmt: skip


@dataclass
class BackboneTuneConfig(InfoNCERecipe):
    """Recipe of a fine-tuning run (YAML keys of the same names; the loss keys of :class:`InfoNCERecipe`)."""

    train_shards: Sequence[str] = ("data/wide/train",)  # their view caches: SHARDS/cache_xfeat_mnv2
    val_shards: str = "data/wide/val"  # its synth_config names the shape-degenerate objects left out
    out: str = "runs/backbone_tune"
    steps: int = 2000
    batch_pairs: int = 8
    n_points: int = 384
    lr: float = 1e-4
    warmup: int = 50
    val_every: int = 100
    parts: Sequence[str] = ("xfeat", "mnv2")  # whose late layers train; the others stay frozen


def _shards_caches(shards: str | Path) -> tuple[Path, Path]:
    from cogpose.data.view_cache import cache_dir_for

    return cache_dir_for(shards, "xfeat_mnv2"), acts_dir_for(shards)


def _late_feats(backbone, acts: dict, views: Sequence[int], idx: torch.Tensor | None = None) -> torch.Tensor:
    """Backbone features ``[len(views), N, dim]`` of cached views at their cached points (``idx [len(views), N]``:
    which of them; None: all)."""
    uv = acts["uv"][list(views)]
    if idx is not None:
        uv = torch.gather(uv, 1, idx[..., None].expand(-1, -1, 2))
    a = {"xfeat": acts["xfeat"][list(views)].float(), "mnv2": acts["mnv2"][list(views)].float()}
    s = acts["image_size"]
    return backbone.late(a, uv, (s, s))


def validate_backbone(backbone, val: dict, val_acts: dict, pairs, step: int, batch: int = 32) -> dict[str, Any]:
    """The feature yardstick (:func:`cogpose.eval.feature_match.feature_inlier_shares`) of the backbone's features
    on ``pairs`` of the cached ``val`` views; ``wide`` = the mean of the two widest bins."""
    from cogpose.eval.feature_match import feature_inlier_shares

    views = sorted({v for q, r, _ in pairs for v in (q, r)})
    feats = torch.zeros(*val["points"].shape[:2], backbone.dim)
    with torch.inference_mode():
        for s in range(0, len(views), batch):
            vs = views[s : s + batch]
            feats[vs] = _late_feats(backbone, val_acts, vs)
    res = feature_inlier_shares(lambda p, v, f: f, {**val, "feats": feats}, pairs)
    return {"step": step, "kind": "val", **res, "wide": float(np.mean([res["90-120"], res["120-180"]]))}


def save_backbone_weights(backbone, path: Path, meta: dict) -> None:
    """``{"xfeat": state, "mnv2": state, "meta": ...}``: the file ``build_backbone("xfeat_mnv2", finetuned=path)`` loads."""
    from cogpose.train.descriptor import save_state

    obj: dict[str, Any] = {"meta": json.loads(json.dumps(meta, default=str))}
    for part in ("xfeat", "mnv2"):
        net = getattr(backbone, part)
        if net is not None:
            obj[part] = {k: v.detach().clone() for k, v in net.state_dict().items()}
    save_state(obj, path)


def late_layers_run(backbone, cfg: Any, out: Path) -> tuple:
    """The trainable late layers of ``backbone`` (``cfg.parts``), their AdamW and the run's state resumed from
    ``out/state.pt``: ``(late ModuleList, params, opt, state_path, step, best)``."""
    from cogpose.train.descriptor import resume_state

    late = torch.nn.ModuleList(backbone.late_modules(list(cfg.parts)))
    params = list(late.parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    state_path = out / "state.pt"
    step, best = resume_state(state_path, late, opt, key="late")
    return late, params, opt, state_path, step, best


def train_backbone(cfg: BackboneTuneConfig, progress: bool = True) -> Path:
    """Run (or resume) the recipe ``cfg`` (activation caches built first when missing); returns the folder."""
    from tqdm import tqdm

    from cogpose.data.view_cache import CachedPairDataset, load_view_cache
    from cogpose.eval.feature_match import select_cache_pairs
    from cogpose.eval.wide import synth_symmetries
    from cogpose.features import build_backbone
    from cogpose.train.descriptor import RunLog, contrastive_step, infonce_loss, open_run, save_state, warmup_cosine

    out = open_run(cfg)
    backbone = build_backbone("xfeat_mnv2")  # eval mode throughout (module docstring)
    for shards in [*cfg.train_shards, cfg.val_shards]:
        vc, ac = _shards_caches(shards)
        build_activation_cache(shards, vc, backbone, ac, progress=progress)
    late, params, opt, state_path, step, best = late_layers_run(backbone, cfg, out)
    train = load_view_cache([_shards_caches(s)[0] for s in cfg.train_shards])
    acts = load_activation_cache([_shards_caches(s)[1] for s in cfg.train_shards], train["name"])
    val = load_view_cache(_shards_caches(cfg.val_shards)[0])
    val_acts = load_activation_cache(_shards_caches(cfg.val_shards)[1], val["name"])
    degenerate = synth_symmetries([cfg.val_shards])[2]
    val_pairs = select_cache_pairs(val, cfg.val_per_bin, seed=5, exclude_objects=degenerate)
    per_epoch = cfg.ckpt_every * cfg.batch_pairs
    nvalid = train["valid"].sum(1)

    def lr_at(s: int) -> float:
        return warmup_cosine(s, cfg.lr, cfg.warmup, cfg.steps)

    runlog = RunLog(out, cfg.log_every)
    bar = tqdm(total=cfg.steps, initial=step, desc="backbone", unit="step", disable=not progress)
    if step == 0:  # the frozen backbone's own share: what fine-tuning starts from
        row = validate_backbone(backbone, val, val_acts, val_pairs, 0)
        runlog.write(row)
        bar.write(f"val step 0 (frozen): wide {row['wide']:.3f}")
    while step < cfg.steps:
        # one "epoch" = ckpt_every steps, its pair and point stream a pure function of (seed, epoch): a resumed run
        # replays what an uninterrupted one would have drawn
        epoch = step // cfg.ckpt_every
        ds = CachedPairDataset(train, n_fine=1, n_coarse=1, pairs_per_epoch=per_epoch, seed=cfg.seed, epoch=epoch,
                               bin_weights=cfg.bin_weights)  # fmt: skip
        rng = np.random.default_rng([cfg.seed, epoch, 0xBB7E])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        for k in range(cfg.ckpt_every):
            pairs = [ds.draw(rng, epoch * per_epoch + k * cfg.batch_pairs + j) for j in range(cfg.batch_pairs)]
            views = [v for qr in pairs for v in qr]
            idx, val_m = [], []
            for v in views:  # the stored sample puts the valid points first (padding repeats them)
                nv = int(nvalid[v])
                if nv >= cfg.n_points:
                    idx.append(torch.randperm(nv, generator=gen)[: cfg.n_points])
                    val_m.append(torch.ones(cfg.n_points, dtype=torch.bool))
                else:
                    idx.append(torch.cat([torch.arange(nv), torch.zeros(cfg.n_points - nv, dtype=torch.long)]))
                    val_m.append(torch.arange(cfg.n_points) < nv)
            idx_t, vm = torch.stack(idx), torch.stack(val_m)
            pts = torch.gather(train["points"][views], 1, idx_t[..., None].expand(-1, -1, 3)).float()
            T = torch.stack([(train["pose"][q] @ torch.linalg.inv(train["pose"][r])).float() for q, r in pairs])
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            f = _late_feats(backbone, acts, views, idx_t)
            loss, info = infonce_loss(f[0::2], f[1::2], pts[0::2], pts[1::2], vm[0::2], vm[1::2], T, cfg.pos_radius, cfg.tau)
            step, best = contrastive_step(
                loss, info, opt, params, step, cfg, lr_at, bar, runlog, best,
                lambda s: validate_backbone(backbone, val, val_acts, val_pairs, s),
                lambda s, row: save_backbone_weights(backbone, out / "backbone.pt",
                                                     {"step": s, "val": row, "config": dataclasses.asdict(cfg)}))
            if step >= cfg.steps:
                break
        save_state({"late": late.state_dict(), "opt": opt.state_dict(), "step": step, "best": best}, state_path)
    return finish_backbone_run(backbone, out, step, cfg, bar, runlog)


def finish_backbone_run(backbone, out: Path, step: int, cfg: Any, bar: Any, runlog: Any) -> Path:
    """The end of a backbone run (this module's, :mod:`cogpose.train.novel_tune`'s): the bar and log closed, the
    weights file written when no validation wrote one; returns ``out``."""
    bar.close()
    runlog.close()
    if not (out / "backbone.pt").is_file():
        save_backbone_weights(backbone, out / "backbone.pt", {"step": step, "config": dataclasses.asdict(cfg)})
    return out


def load_tune_config(path: str | None, overrides: Sequence[str] = ()) -> BackboneTuneConfig:
    """A :class:`BackboneTuneConfig` from YAML ``path`` (None: the defaults) with ``key=value`` overrides."""
    from cogpose.config import load_recipe

    return load_recipe(BackboneTuneConfig, path, overrides)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cogpose.train.backbone_tune", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--config", default=None, help="YAML recipe (keys of BackboneTuneConfig)")
    ap.add_argument("--build-only", action="store_true", help="only build the activation caches")
    ap.add_argument("overrides", nargs="*", help="key=value overrides, e.g. steps=100 out=runs/x")
    args = ap.parse_args(argv)
    cfg = load_tune_config(args.config, args.overrides)
    if args.build_only:
        torch.set_num_threads(int(cfg.threads))
        for shards in [*cfg.train_shards, cfg.val_shards]:
            print(f"activations: {build_activation_cache(shards, _shards_caches(shards)[0])}")
        return
    print(f"backbone run: {train_backbone(cfg)}")


if __name__ == "__main__":
    main()
