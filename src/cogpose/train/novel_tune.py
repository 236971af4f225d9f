"""Fine-tuning the backbone's late layers for the reference's novel views: the query masked, the reference rendered.

With the novel views (:mod:`cogpose.features.novel_view`) the backbone describes the query with its background
blacked out and the reference in a splatted re-rendering near the query's viewpoint: the two crops differ in what
a rendering changes (splat edges, filled holes, resampling, the residual turn of a viewpoint grid 40 deg apart),
not in a wide baseline. Even rendered under the GT pose the frozen backbone's nearest neighbours are right for only
0.60-0.73 / 0.52-0.53 of the query points at 90-120 / 120-180 deg (docs/FEATURES.md). Here the late layers of
:mod:`cogpose.train.backbone_tune` (the same 1.05 M parameters, the same multi-positive InfoNCE) are trained on
exactly those crops: per training pair the query masked and the reference rendered by the query's camera under the
GT relative pose turned by up to ``jitter_deg`` about the object's centroid (a share ``own_share`` keeps the
reference's own masked crop), as :mod:`cogpose.train.novel_pairs` draws them for the network.

The frozen early activations of both crops are computed once (:func:`build_novel_acts`, ``PAIRS/shard-XXXXXX.pt``,
float16, written atomically per file of ``per_file`` pairs; a rerun writes only the missing files); a step runs the
late layers on them. The output weights load as any fine-tuned backbone (``finetuned=FILE``); the run folder is
:mod:`cogpose.train.backbone_tune`'s (``state.pt`` every ``ckpt_every`` steps, ``metrics.jsonl``, ``backbone.pt``
of the best validation: the mean nearest-neighbour inlier share of the two widest bins on held-out pairs rendered
the same way)::

    python -m cogpose.train.novel_tune --config configs/backbone/xfeat_mnv2_novel.yaml [key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.train.backbone_tune import BackboneTuneConfig

__all__ = ["NovelTuneConfig", "EarlyRecorder", "build_novel_acts", "load_novel_acts", "train_novel_backbone", "main"]

NOVEL_ACTS_VERSION = 1


class EarlyRecorder(torch.nn.Module):
    """Stands in for the backbone in :class:`~cogpose.features.novel_view.NovelViewSearch`'s describe calls: keeps
    the last crop's early activations (``xfeat [64, s, s]``, ``mnv2 [32, s, s]`` float16) and its points' crop pixels
    ``uv [N, 2]`` in ``last``, and returns zero features ``[B, N, dim]`` (nobody reads them)."""

    def __init__(self, backbone: torch.nn.Module) -> None:
        super().__init__()
        self.backbone, self.dim = backbone, int(backbone.dim)
        self.last: dict[str, torch.Tensor] | None = None

    def forward(self, images: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        if images.shape[0] != 1:
            raise InputError(f"EarlyRecorder: one crop at a time, got {images.shape[0]}")
        a = self.backbone.early(images)
        self.last = {"xfeat": a["xfeat"][0].to(torch.float16), "mnv2": a["mnv2"][0].to(torch.float16),
                     "uv": uv[0].float().cpu()}  # fmt: skip
        return torch.zeros(images.shape[0], uv.shape[1], self.dim)


@dataclass
class NovelTuneConfig(BackboneTuneConfig):
    """Recipe (YAML keys of the same names): :class:`BackboneTuneConfig`'s, and the pairs' (see the module)."""

    out: str = "runs/backbone_novel"
    # training pairs drawn from train_shards' view caches (draw_pairs, bin_weights); each step draws its pairs from
    # them with bin_weights again, so with (1, 1, 1, 2, 2) 8 / 11 of the steps' pairs are at 90-180 deg (4 / 7 of
    # the pool); the recipe's backbone (state/backbone_novel) was trained so
    pairs: int = 2400
    pairs_dir: str = "data/wide/train/novel_acts"  # where their activations go (re-created by this command)
    val_dir: str = "data/wide/val/novel_acts"
    jitter_deg: float = 30.0
    own_share: float = 0.1
    per_file: int = 200
    val_seed: int = 4  # the held-out pairs' draw (select_cache_pairs); the yardstick's own draws are seeds 5-7


def _pair_record(recorder: EarlyRecorder, search: Any, cache: dict, views: dict[int, Any], q: int, r: int,
                 rng: np.random.Generator, jitter_deg: float, own_share: float, pix: dict[int, np.ndarray],
                 own: dict[int, dict], clouds: dict[int, tuple]) -> dict:
    """One pair's activations: the query masked, the reference rendered near the query's viewpoint (or its own
    masked crop), ``seen [n_store]``: the reference points the crop shows."""
    from cogpose.train.novel_pairs import render_near_query

    for v in (q, r):
        if v not in own:
            search.describe_query(recorder, views[v], pix[v])
            own[v] = recorder.last
    rec_r, seen, rendered = own[r], cache["valid"][r].bool(), False
    if rng.random() >= own_share:
        if r not in clouds:
            clouds[r] = search.cloud(views[r])
        got = render_near_query(recorder, search, cache, views, q, r, rng, jitter_deg, clouds[r])
        if got is not None:
            rec_r, seen, rendered = recorder.last, got[1].bool(), True
    return {"q": q, "r": r, "query": own[q], "reference": rec_r, "seen": seen, "rendered": rendered}


def build_novel_acts(cache_dir: str | Path, shards: str | Path, out: str | Path, pairs: np.ndarray,
                     jitter_deg: float = 30.0, own_share: float = 0.1, per_file: int = 200, seed: int = 0,
                     backbone: torch.nn.Module | None = None, progress: bool = True) -> Path:
    """The early activations of ``pairs [P, 3]`` (query view, reference view, bin) of the view cache ``cache_dir``
    (of the synth folder ``shards``) rendered as the module says, to ``out/shard-XXXXXX.pt`` (``per_file`` pairs each:
    ``q``, ``r``, ``bin`` ``[n]``, ``xfeat [n, 2, 64, s, s]`` / ``mnv2 [n, 2, 32, s, s]`` float16 (query, reference),
    ``uv [n, 2, n_store, 2]``, ``seen [n, n_store]``, ``rendered [n]``). Files already there are kept (resume) when
    ``out/novel_acts_meta.json`` holds the same parameters; other parameters are an error."""
    from cogpose.data.view_cache import cache_shard_views, load_view_cache, view_sample
    from cogpose.features.novel_view import NovelViewSearch
    from cogpose.train.descriptor import save_state
    from cogpose.train.novel_pairs import files_to_write

    cache = load_view_cache(cache_dir)
    meta = cache["meta"]
    if meta.get("backbone") != "xfeat_mnv2":
        raise InputError(f"novel acts: the view cache {cache_dir} is of backbone {meta.get('backbone')!r}, not xfeat_mnv2")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 3)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = {"version": NOVEL_ACTS_VERSION, "view_cache": str(cache_dir), "cache_meta": meta,
              "pairs_sha1": hashlib.sha1(pairs.tobytes()).hexdigest(), "n_pairs": int(len(pairs)),
              "jitter_deg": float(jitter_deg), "own_share": float(own_share), "per_file": int(per_file),
              "seed": int(seed)}  # fmt: skip
    mp = out / "novel_acts_meta.json"
    if mp.is_file() and json.loads(mp.read_text()) != json.loads(json.dumps(params, default=str)):
        raise InputError(f"novel acts {out}: written with other parameters ({mp}); remove the folder or pass another")
    mp.write_text(json.dumps(params, indent=1, default=str))
    if backbone is None:
        from cogpose.features import build_backbone

        backbone = build_backbone("xfeat_mnv2")
    recorder = EarlyRecorder(backbone)
    n_store, image_size, vseed = int(meta["n_store"]), int(meta["image_size"]), int(meta["seed"])
    search = NovelViewSearch(image_size=image_size)
    _, todo, bar = files_to_write(out, len(pairs), per_file, "novel acts", progress)
    with torch.inference_mode():
        for k in todo:
            chunk = pairs[k * per_file : (k + 1) * per_file]
            views = cache_shard_views(cache, sorted({int(v) for v in chunk[:, :2].ravel()}), shards)
            pix = {v: view_sample(views[v], str(cache["name"][v]), n_store, vseed)[1] for v in views}
            own: dict[int, dict] = {}
            clouds: dict[int, tuple] = {}
            recs = []
            for j, (q, r, _) in enumerate(chunk.tolist()):
                rng = np.random.default_rng([int(seed), k * per_file + j])
                recs.append(_pair_record(recorder, search, cache, views, q, r, rng, jitter_deg, own_share, pix, own, clouds))
                if bar is not None:
                    bar.update(1)
            obj = {"q": torch.as_tensor(chunk[:, 0]), "r": torch.as_tensor(chunk[:, 1]), "bin": torch.as_tensor(chunk[:, 2]),
                   "xfeat": torch.stack([torch.stack([p["query"]["xfeat"], p["reference"]["xfeat"]]) for p in recs]),
                   "mnv2": torch.stack([torch.stack([p["query"]["mnv2"], p["reference"]["mnv2"]]) for p in recs]),
                   "uv": torch.stack([torch.stack([p["query"]["uv"], p["reference"]["uv"]]) for p in recs]),
                   "seen": torch.stack([p["seen"] for p in recs]),
                   "rendered": torch.tensor([p["rendered"] for p in recs]), "image_size": image_size}  # fmt: skip
            save_state(obj, out / f"shard-{k:06d}.pt")
    if bar is not None:
        bar.close()
    return out


def load_novel_acts(folder: str | Path) -> dict:
    """The files of :func:`build_novel_acts` in ``folder`` concatenated (``q``, ``r``, ``bin``, ``xfeat``, ``mnv2``,
    ``uv``, ``seen``, ``rendered``, ``image_size``)."""
    files = sorted(Path(folder).glob("shard-*.pt"))
    if not files:
        raise InputError(f"novel acts {folder}: no shard-*.pt files (python -m cogpose.train.novel_tune --build-only)")
    parts = [torch.load(f, map_location="cpu", weights_only=False) for f in files]
    keys = ("q", "r", "bin", "xfeat", "mnv2", "uv", "seen", "rendered")
    return {**{k: torch.cat([p[k] for p in parts]) for k in keys}, "image_size": int(parts[0]["image_size"])}


def _late(backbone, acts: dict, idx: Sequence[int], role: int, uv: torch.Tensor) -> torch.Tensor:
    """Late features ``[len(idx), N, dim]`` of pairs ``idx``' query (``role`` 0) or reference (1) crops at ``uv``."""
    a = {"xfeat": acts["xfeat"][list(idx), role].float(), "mnv2": acts["mnv2"][list(idx), role].float()}
    s = acts["image_size"]
    return backbone.late(a, uv, (s, s))


def validate_novel(backbone, cache: dict, acts: dict, step: int, batch: int = 16) -> dict[str, Any]:
    """The feature yardstick (:func:`cogpose.eval.feature_match.pair_feature_shares`) on the held-out pairs ``acts``
    of ``cache``, the reference points the rendering does not show given zero features; ``wide`` = the mean of the
    two widest bins."""
    from cogpose.eval.feature_match import pair_feature_shares

    feats = {}
    with torch.inference_mode():
        for s in range(0, len(acts["q"]), batch):
            idx = list(range(s, min(s + batch, len(acts["q"]))))
            fq = _late(backbone, acts, idx, 0, acts["uv"][idx, 0])
            fr = _late(backbone, acts, idx, 1, acts["uv"][idx, 1]) * acts["seen"][idx, :, None]
            for j, i in enumerate(idx):
                feats[(int(acts["q"][i]), int(acts["r"][i]))] = (fq[j], fr[j])
    pairs = [(int(q), int(r), int(b)) for q, r, b in zip(acts["q"], acts["r"], acts["bin"])]
    res = pair_feature_shares(cache, pairs, feats)
    return {"step": step, "kind": "val", **res, "wide": float(np.mean([res["90-120"], res["120-180"]]))}


def _build_all(cfg: NovelTuneConfig, backbone, progress: bool) -> None:
    """The training and validation pairs' activations (skipped where written)."""
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import select_cache_pairs
    from cogpose.eval.wide import synth_symmetries
    from cogpose.train.backbone_tune import _shards_caches
    from cogpose.train.novel_pairs import draw_pairs

    if len(cfg.train_shards) != 1:
        raise InputError(f"novel tune train_shards: one synth folder, got {list(cfg.train_shards)}")
    train_vc = _shards_caches(cfg.train_shards[0])[0]
    pairs = draw_pairs(load_view_cache(train_vc), cfg.pairs, cfg.bin_weights, cfg.seed)
    build_novel_acts(train_vc, cfg.train_shards[0], cfg.pairs_dir, pairs, cfg.jitter_deg, cfg.own_share,
                     cfg.per_file, cfg.seed, backbone, progress)  # fmt: skip
    val_vc = _shards_caches(cfg.val_shards)[0]
    val = load_view_cache(val_vc)
    val_pairs = np.asarray(select_cache_pairs(val, cfg.val_per_bin, seed=cfg.val_seed,
                                              exclude_objects=synth_symmetries([cfg.val_shards])[2]))  # fmt: skip
    build_novel_acts(val_vc, cfg.val_shards, cfg.val_dir, val_pairs, cfg.jitter_deg, 0.0, cfg.per_file, cfg.seed + 1,
                     backbone, progress)  # fmt: skip


def train_novel_backbone(cfg: NovelTuneConfig, progress: bool = True) -> Path:
    """Run (or resume) the recipe ``cfg`` (the pairs' activations built first where missing); returns the folder."""
    from tqdm import tqdm

    from cogpose.data.view_cache import load_view_cache
    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import _shards_caches, finish_backbone_run, late_layers_run, save_backbone_weights
    from cogpose.train.descriptor import RunLog, contrastive_step, infonce_loss, open_run, save_state, warmup_cosine

    out = open_run(cfg)
    backbone = build_backbone("xfeat_mnv2")  # eval mode throughout (cogpose.train.backbone_tune)
    _build_all(cfg, backbone, progress)
    late, params, opt, state_path, step, best = late_layers_run(backbone, cfg, out)
    train = load_view_cache(_shards_caches(cfg.train_shards[0])[0])
    acts = load_novel_acts(cfg.pairs_dir)
    val = load_view_cache(_shards_caches(cfg.val_shards)[0])
    val_acts = load_novel_acts(cfg.val_dir)
    n_pairs = len(acts["q"])
    valid_q = train["valid"][acts["q"]].bool()
    valid_r = train["valid"][acts["r"]].bool() & acts["seen"]
    T_all = torch.stack([(train["pose"][q] @ torch.linalg.inv(train["pose"][r])).float()
                         for q, r in zip(acts["q"].tolist(), acts["r"].tolist())])  # fmt: skip

    def lr_at(s: int) -> float:
        return warmup_cosine(s, cfg.lr, cfg.warmup, cfg.steps)

    def subset(valid: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        nv = torch.nonzero(valid).flatten()
        if len(nv) >= cfg.n_points:
            return nv[torch.randperm(len(nv), generator=gen)[: cfg.n_points]], torch.ones(cfg.n_points, dtype=torch.bool)
        pad = nv[:1].expand(cfg.n_points - len(nv)) if len(nv) else torch.zeros(cfg.n_points, dtype=torch.long)
        return torch.cat([nv, pad])[: cfg.n_points], torch.arange(cfg.n_points) < len(nv)

    runlog = RunLog(out, cfg.log_every)
    bar = tqdm(total=cfg.steps, initial=step, desc="backbone (novel)", unit="step", disable=not progress)
    if step == 0:
        row = validate_novel(backbone, val, val_acts, 0)
        runlog.write(row)
        bar.write(f"val step 0 (frozen): wide {row['wide']:.3f}")
    w = np.asarray(cfg.bin_weights, dtype=np.float64)[acts["bin"].numpy()]
    p_pair = w / w.sum()  # each step's draw of pairs (see NovelTuneConfig.pairs)
    while step < cfg.steps:
        epoch = step // cfg.ckpt_every  # the epoch's draws a pure function of (seed, epoch): resumes replay them
        rng = np.random.default_rng([cfg.seed, epoch, 0x70E1])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        for _ in range(cfg.ckpt_every):
            idx = rng.choice(n_pairs, size=cfg.batch_pairs, replace=False, p=p_pair).tolist()
            iq, mq, ir, mr = [], [], [], []
            for i in idx:
                a, b = subset(valid_q[i], gen)
                c, d = subset(valid_r[i], gen)
                iq.append(a), mq.append(b), ir.append(c), mr.append(d)
            iq_t, ir_t, vq, vr = torch.stack(iq), torch.stack(ir), torch.stack(mq), torch.stack(mr)
            pq = torch.gather(train["points"][acts["q"][idx]].float(), 1, iq_t[..., None].expand(-1, -1, 3))
            pr = torch.gather(train["points"][acts["r"][idx]].float(), 1, ir_t[..., None].expand(-1, -1, 3))
            uq = torch.gather(acts["uv"][idx, 0], 1, iq_t[..., None].expand(-1, -1, 2))
            ur = torch.gather(acts["uv"][idx, 1], 1, ir_t[..., None].expand(-1, -1, 2))
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            fq, fr = _late(backbone, acts, idx, 0, uq), _late(backbone, acts, idx, 1, ur)
            loss, info = infonce_loss(fq, fr, pq, pr, vq, vr, T_all[idx], cfg.pos_radius, cfg.tau)
            step, best = contrastive_step(
                loss, info, opt, params, step, cfg, lr_at, bar, runlog, best,
                lambda s: validate_novel(backbone, val, val_acts, s),
                lambda s, row: save_backbone_weights(backbone, out / "backbone.pt",
                                                     {"step": s, "val": row, "config": dataclasses.asdict(cfg)}))
            if step >= cfg.steps:
                break
        save_state({"late": late.state_dict(), "opt": opt.state_dict(), "step": step, "best": best}, state_path)
    return finish_backbone_run(backbone, out, step, cfg, bar, runlog)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m cogpose.train.novel_tune", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--config", default=None, help="YAML recipe (keys of NovelTuneConfig)")
    ap.add_argument("--build-only", action="store_true", help="only build the pairs' activations")
    ap.add_argument("overrides", nargs="*", help="key=value overrides, e.g. steps=100 out=runs/x")
    args = ap.parse_args(argv)
    from cogpose.config import load_recipe

    cfg = load_recipe(NovelTuneConfig, args.config, args.overrides)
    if args.build_only:
        from cogpose.features import build_backbone

        torch.set_num_threads(int(cfg.threads))
        _build_all(cfg, build_backbone("xfeat_mnv2"), True)
        return
    print(f"backbone run: {train_novel_backbone(cfg)}")


if __name__ == "__main__":
    main()
