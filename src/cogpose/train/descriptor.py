"""Training of the learned point descriptor (:mod:`cogpose.features.point_descriptor`) on rendered view pairs.

Loss: multi-positive InfoNCE on GT correspondences (in the spirit of the contrastive descriptor losses of FCGF /
PPF-FoldNet's supervised successors). For a pair of views of one object with GT ``T_q_r``, a query point's
positives are the reference points within ``pos_radius x`` the object size of it under the GT; with ``z`` the
cosine similarities over temperature ``tau``,
``L_i = -log sum_{j in pos(i)} exp z_ij + log sum_j exp z_ij``, averaged over the query points with a positive, and
the same from the reference side. Pairs come from a view cache (:class:`cogpose.data.view_cache.CachedPairDataset`,
GT-rotation bins weighted by ``bin_weights``: the wide bins are where the frozen features fail).

The job checkpoints every ``ckpt_every`` steps to ``OUT/state.pt`` (model, optimiser, step, the metrics so far)
and resumes from it; ``OUT/metrics.jsonl`` gets one line per logged step and one per validation (the feature
yardstick of :mod:`cogpose.eval.feature_match` on fixed held-out pairs); ``OUT/descriptor.pt`` is the weights
file of the best validation so far (mean share over the two widest bins).

    python -m cogpose.train.descriptor --config configs/descriptor/geom_app.yaml [key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cogpose.errors import InputError

__all__ = ["DescriptorTrainConfig", "infonce_loss", "train_descriptor", "main"]


@dataclass
class DescriptorTrainConfig:
    """Recipe of a descriptor run (YAML keys of the same names; ``model`` overrides ``point_descriptor.default_conf``)."""

    train_caches: Sequence[str] = ("data/wide/train/cache_xfeat_mnv2",)
    val_cache: str = "data/wide/val/cache_xfeat_mnv2"
    val_shards: str = "data/wide/val"  # its synth_config names the shape-degenerate objects left out ("": none)
    out: str = "runs/descriptor"
    steps: int = 3000
    batch_pairs: int = 12
    n_points: int = 512  # points per view per training step (a fresh random subset of the cached 1024)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    tau: float = 0.07
    pos_radius: float = 0.05  # positives within this x object size (the yardstick counts 0.1 x as right)
    bin_weights: Sequence[float] = (1.0, 1.0, 1.0, 2.0, 2.0)
    log_every: int = 25
    val_every: int = 250
    val_per_bin: int = 24
    ckpt_every: int = 50
    seed: int = 0
    threads: int = 1
    reload_cache: bool = False  # re-read the training caches at every checkpoint when shards were added (a cache
    # that is still being built: training starts on what is there; a resumed run then differs from an uninterrupted one)
    model: dict = field(default_factory=dict)


def infonce_loss(
    dq: torch.Tensor, dr: torch.Tensor, pq: torch.Tensor, pr: torch.Tensor, vq: torch.Tensor, vr: torch.Tensor,
    T_q_r: torch.Tensor, pos_radius: float, tau: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Symmetric multi-positive InfoNCE (module docstring) of descriptors ``dq [B, N, d]``, ``dr [B, M, d]`` of
    points ``pq [B, N, 3]``, ``pr [B, M, 3]`` (mm, own camera), ``vq``, ``vr`` bool masks, GT ``T_q_r [B, 4, 4]``.
    Returns the loss and ``{"nn_inlier": share of query points with a positive whose argmax is a positive}``."""
    pr_in_q = pr @ T_q_r[:, :3, :3].transpose(1, 2) + T_q_r[:, None, :3, 3]
    vrm = vr[:, None, :] & vq[:, :, None]
    cen = (pr * vr[..., None]).sum(1) / vr.sum(1, keepdim=True).clamp_min(1)
    size = 2 * ((pr - cen[:, None]).norm(dim=-1) * vr).amax(1)  # [B]
    d = torch.cdist(pq, pr_in_q)
    pos = (d <= (pos_radius * size)[:, None, None]) & vrm  # [B, N, M]
    z = (dq @ dr.transpose(1, 2)) / tau
    z = z.masked_fill(~vrm, -1e4)
    total, n_terms = z.new_zeros(()), 0
    for zz, pp in ((z, pos), (z.transpose(1, 2), pos.transpose(1, 2))):
        has = pp.any(-1)
        if not bool(has.any()):
            continue
        lse_all = torch.logsumexp(zz, -1)
        lse_pos = torch.logsumexp(zz.masked_fill(~pp, -1e4), -1)
        total = total + (lse_all - lse_pos)[has].mean()
        n_terms += 1
    with torch.no_grad():
        has = pos.any(-1)
        hit = torch.gather(pos, 2, z.argmax(-1, keepdim=True))[..., 0]
        nn_inl = float((hit & has).sum() / has.sum().clamp_min(1))
    return total / max(n_terms, 1), {"nn_inlier": nn_inl}


def _stack(samples: list[dict]) -> dict[str, torch.Tensor]:
    keys = ("q_points", "r_points", "q_valid", "r_valid", "q_feats", "r_feats", "T_q_r")
    return {k: torch.stack([s[k] for s in samples]) for k in keys}


def _validate(model, val: dict, pairs, step: int) -> dict[str, Any]:
    from cogpose.eval.feature_match import feature_inlier_shares

    model.eval()
    res = feature_inlier_shares(lambda p, v, f: model(p, v, f), val, pairs)
    model.train()
    wide = [res["90-120"], res["120-180"]]
    return {"step": step, "kind": "val", **res, "wide": float(np.mean(wide))}


def _cache_files(caches: Sequence[str]) -> int:
    return sum(len(list(Path(c).glob("shard-*.pt"))) for c in caches)


def train_descriptor(cfg: DescriptorTrainConfig, progress: bool = True) -> Path:
    """Run (or resume) the recipe ``cfg``; returns the folder. See the module docstring."""
    from tqdm import tqdm

    from cogpose.data.view_cache import CachedPairDataset, load_view_cache
    from cogpose.eval.feature_match import select_cache_pairs
    from cogpose.eval.wide import synth_symmetries
    from cogpose.features.point_descriptor import PointDescriptor, save_descriptor
    from cogpose.io import atomic_write_bytes

    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1, default=list))
    torch.manual_seed(cfg.seed)
    model = PointDescriptor(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best = 0, -1.0
    state_path = out / "state.pt"
    if state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        step, best = int(st["step"]), float(st["best"])
    train = load_view_cache(list(cfg.train_caches))
    if model.conf["d_in"] and train["feats"].shape[-1] != model.conf["d_in"]:
        raise InputError(f"model.d_in: {model.conf['d_in']}, but the cache's features are {train['feats'].shape[-1]}-d")
    val = load_view_cache(cfg.val_cache)
    degenerate = synth_symmetries([cfg.val_shards])[2] if cfg.val_shards else []
    val_pairs = select_cache_pairs(val, cfg.val_per_bin, seed=5, exclude_objects=degenerate)
    per_epoch = cfg.ckpt_every * cfg.batch_pairs

    def lr_at(s: int) -> float:
        if s < cfg.warmup:
            return cfg.lr * (s + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    metrics_f = open(out / "metrics.jsonl", "a")
    bar = tqdm(total=cfg.steps, initial=step, desc="descriptor", unit="step", disable=not progress)
    model.train()
    acc: dict[str, list[float]] = {}
    t0 = time.time()
    n_files = _cache_files(cfg.train_caches)
    while step < cfg.steps:
        if cfg.reload_cache and _cache_files(cfg.train_caches) != n_files:
            n_files = _cache_files(cfg.train_caches)
            train = load_view_cache(list(cfg.train_caches))
            bar.write(f"training cache re-read: {len(train['name'])} views")
        # one "epoch" = ckpt_every steps; its pair stream is a pure function of (seed, epoch): resuming at an epoch
        # boundary replays exactly the stream an uninterrupted run would have drawn
        ds = CachedPairDataset(train, n_fine=cfg.n_points, n_coarse=1, pairs_per_epoch=per_epoch, seed=cfg.seed,
                               epoch=step // cfg.ckpt_every, bin_weights=cfg.bin_weights)  # fmt: skip
        it = iter(ds)
        for _ in range(cfg.ckpt_every):
            b = _stack([next(it) for _ in range(cfg.batch_pairs)])
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            dq = model(b["q_points"], b["q_valid"], b["q_feats"])
            dr = model(b["r_points"], b["r_valid"], b["r_feats"])
            loss, info = infonce_loss(dq, dr, b["q_points"], b["r_points"], b["q_valid"], b["r_valid"], b["T_q_r"],
                                      cfg.pos_radius, cfg.tau)  # fmt: skip
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            step += 1
            bar.update(1)
            acc.setdefault("loss", []).append(float(loss.detach()))
            acc.setdefault("nn_inlier", []).append(info["nn_inlier"])
            if step % cfg.log_every == 0:
                row = {"step": step, "kind": "train", **{k: float(np.mean(v)) for k, v in acc.items()},
                       "lr": lr_at(step), "s_per_step": (time.time() - t0) / cfg.log_every}  # fmt: skip
                acc, t0 = {}, time.time()
                metrics_f.write(json.dumps(row) + "\n")
                metrics_f.flush()
                bar.set_postfix(loss=f"{row['loss']:.3f}", inl=f"{row['nn_inlier']:.2f}")
            if step % cfg.val_every == 0 or step == cfg.steps:
                row = _validate(model, val, val_pairs, step)
                metrics_f.write(json.dumps(row) + "\n")
                metrics_f.flush()
                bar.write("val step %d: %s" % (step, " ".join(f"{k} {row[k]:.3f}" for k in row if "/" not in k
                                                              and k not in ("step", "kind"))))  # fmt: skip
                if row["wide"] > best:
                    best = row["wide"]
                    save_descriptor(model, out / "descriptor.pt", meta={"step": step, "val": row, "config": dataclasses.asdict(cfg)})
            if step >= cfg.steps:
                break
        import io

        buf = io.BytesIO()
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "best": best}, buf)
        atomic_write_bytes(buf.getvalue(), state_path)
    bar.close()
    metrics_f.close()
    if not (out / "descriptor.pt").is_file():
        save_descriptor(model, out / "descriptor.pt", meta={"step": step, "config": dataclasses.asdict(cfg)})
    return out


def load_descriptor_config(path: str | None, overrides: Sequence[str] = ()) -> DescriptorTrainConfig:
    """A :class:`DescriptorTrainConfig` from YAML ``path`` (None: the defaults) with ``key=value`` overrides."""
    from cogpose.config import apply_overrides, load_yaml

    base = dataclasses.asdict(DescriptorTrainConfig())
    d = {**base, **(load_yaml(path) if path else {})}
    unknown = set(d) - set(base)
    if unknown:
        raise InputError(f"descriptor config {path}: unknown keys {sorted(unknown)}")
    from cogpose.features.point_descriptor import default_conf

    d["model"] = {**default_conf, **dict(d["model"] or {})}  # so that model.KEY=value overrides are checked
    d = apply_overrides(d, overrides)
    return DescriptorTrainConfig(**d)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cogpose.train.descriptor", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--config", default=None, help="YAML recipe (keys of DescriptorTrainConfig)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides, e.g. steps=100 out=runs/x")
    args = ap.parse_args(argv)
    out = train_descriptor(load_descriptor_config(args.config, args.overrides))
    print(f"descriptor run: {out}")


if __name__ == "__main__":
    main()
