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
from typing import Any, Callable, Sequence

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.geometry.pointcloud import robust_extents

__all__ = ["DescriptorTrainConfig", "InfoNCERecipe", "infonce_loss", "warmup_cosine", "train_descriptor", "main"]


@dataclass
class InfoNCERecipe:
    """The keys every contrastive feature recipe has (this one's and :mod:`cogpose.train.backbone_tune`'s)."""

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


@dataclass
class DescriptorTrainConfig(InfoNCERecipe):
    """Recipe of a descriptor run (YAML keys of the same names; ``model`` overrides ``point_descriptor.default_conf``)."""

    train_caches: Sequence[str] = ("data/wide/train/cache_xfeat_mnv2",)
    val_cache: str = "data/wide/val/cache_xfeat_mnv2"
    val_shards: str = "data/wide/val"  # its synth_config names the shape-degenerate objects left out ("": none)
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
    # the object's size: a robust extent, which the masks' stray background points do not inflate (a plain
    # extent, used before 2026-12-25, reached 1.5x the diameter on 30 % of the synthetic views: blurred positives)
    size = robust_extents(pr, vr)  # [B]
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


def warmup_cosine(step: int, lr: float, warmup: int, steps: int) -> float:
    """Learning rate at ``step``: linear warm-up over ``warmup`` steps, then a cosine to 0 at ``steps``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    return lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, steps - warmup))))


def open_run(cfg: Any) -> Path:
    """Start or resume a recipe's run folder ``cfg.out``: threads, the folder, ``config.json``, the seed."""
    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1, default=list))
    torch.manual_seed(cfg.seed)
    return out


def save_state(obj: dict, path: Path) -> None:
    """``torch.save`` ``obj`` to ``path`` atomically (a run's resumable state)."""
    import io

    from cogpose.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(buf.getvalue(), path)


class RunLog:
    """A run's ``metrics.jsonl`` (appended): validation rows as they come, and every ``log_every`` steps one train
    row with the means of what :meth:`train` collected since the last one."""

    def __init__(self, out: Path, log_every: int) -> None:
        from cogpose.io import open_append

        self.f = open_append(Path(out) / "metrics.jsonl")
        self.log_every, self.acc, self.t0 = int(log_every), {}, time.time()

    def write(self, row: dict) -> None:
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()

    def train(self, step: int, lr: float, **values: float) -> dict | None:
        """Collect one step's values; the train row when ``step`` is a multiple of ``log_every`` (else None)."""
        for k, v in values.items():
            self.acc.setdefault(k, []).append(float(v))
        if step % self.log_every:
            return None
        row = {"step": step, "kind": "train", **{k: float(np.mean(v)) for k, v in self.acc.items()}, "lr": lr,
               "s_per_step": (time.time() - self.t0) / self.log_every}  # fmt: skip
        self.acc, self.t0 = {}, time.time()
        self.write(row)
        return row

    def validation(self, row: dict, best: float, bar: Any, save: Callable[[], None]) -> float:
        """Write a validation ``row``, print its line on the progress ``bar`` and ``save()`` the weights when its
        ``"wide"`` share beats ``best``; returns the best so far."""
        self.write(row)
        bar.write(val_line(row))
        if row["wide"] > best:
            save()
            return float(row["wide"])
        return best

    def close(self) -> None:
        self.f.close()


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params, clip: float = 5.0) -> None:
    """Backward, clip the gradient norm to ``clip``, step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()


def contrastive_step(loss: torch.Tensor, info: dict, opt: torch.optim.Optimizer, params, step: int, cfg: Any,
                     lr_at: Callable[[int], float], bar: Any, runlog: "RunLog", best: float,
                     validate: Callable[[int], dict], save_best: Callable[[int, dict], None]) -> tuple[int, float]:
    """What every contrastive recipe does after its loss (this module's, :mod:`cogpose.train.backbone_tune`'s,
    :mod:`cogpose.train.novel_tune`'s): the optimiser step, the train log, and every ``cfg.val_every`` steps (and
    the last) ``validate(step)`` with ``save_best(step, row)`` on a new best. Returns ``(step, best)``."""
    optimizer_step(opt, loss, params)
    step += 1
    bar.update(1)
    row = runlog.train(step, lr_at(step), loss=float(loss.detach()), nn_inlier=info["nn_inlier"])
    if row is not None:
        bar.set_postfix(loss=f"{row['loss']:.3f}", inl=f"{row['nn_inlier']:.2f}")
    if step % cfg.val_every == 0 or step == cfg.steps:
        row = validate(step)
        best = runlog.validation(row, best, bar, lambda: save_best(step, row))
    return step, best


def resume_state(path: Path, module: torch.nn.Module, opt: torch.optim.Optimizer, key: str = "model") -> tuple[int, float]:
    """Load a :func:`save_state` file (``{key: weights, "opt", "step", "best"}``) into ``module`` and ``opt`` when it
    exists; returns ``(step, best)`` (``(0, -1.0)`` for a new run)."""
    if not path.is_file():
        return 0, -1.0
    st = torch.load(path, map_location="cpu", weights_only=False)
    module.load_state_dict(st[key])
    opt.load_state_dict(st["opt"])
    return int(st["step"]), float(st["best"])


def val_line(row: dict) -> str:
    """One line of a validation row (its bins and summary, not the pair counts)."""
    return "val step %d: %s" % (row["step"], " ".join(f"{k} {row[k]:.3f}" for k in row if "/" not in k
                                                      and k not in ("step", "kind")))  # fmt: skip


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

    out = open_run(cfg)
    model = PointDescriptor(cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state_path = out / "state.pt"
    step, best = resume_state(state_path, model, opt)
    train = load_view_cache(list(cfg.train_caches))
    if model.conf["d_in"] and train["feats"].shape[-1] != model.conf["d_in"]:
        raise InputError(f"model.d_in: {model.conf['d_in']}, but the cache's features are {train['feats'].shape[-1]}-d")
    val = load_view_cache(cfg.val_cache)
    degenerate = synth_symmetries([cfg.val_shards])[2] if cfg.val_shards else []
    val_pairs = select_cache_pairs(val, cfg.val_per_bin, seed=5, exclude_objects=degenerate)
    per_epoch = cfg.ckpt_every * cfg.batch_pairs

    def lr_at(s: int) -> float:
        return warmup_cosine(s, cfg.lr, cfg.warmup, cfg.steps)

    runlog = RunLog(out, cfg.log_every)
    bar = tqdm(total=cfg.steps, initial=step, desc="descriptor", unit="step", disable=not progress)
    model.train()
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
            step, best = contrastive_step(
                loss, info, opt, list(model.parameters()), step, cfg, lr_at, bar, runlog, best,
                lambda s: _validate(model, val, val_pairs, s),
                lambda s, row: save_descriptor(model, out / "descriptor.pt",
                                               meta={"step": s, "val": row, "config": dataclasses.asdict(cfg)}))
            if step >= cfg.steps:
                break
        save_state({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "best": best}, state_path)
    bar.close()
    runlog.close()
    if not (out / "descriptor.pt").is_file():
        save_descriptor(model, out / "descriptor.pt", meta={"step": step, "config": dataclasses.asdict(cfg)})
    return out


def load_descriptor_config(path: str | None, overrides: Sequence[str] = ()) -> DescriptorTrainConfig:
    """A :class:`DescriptorTrainConfig` from YAML ``path`` (None: the defaults) with ``key=value`` overrides."""
    from cogpose.config import load_recipe
    from cogpose.features.point_descriptor import default_conf

    # model defaults merged in, so that model.KEY=value overrides are checked
    return load_recipe(DescriptorTrainConfig, path, overrides, nested={"model": default_conf})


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
