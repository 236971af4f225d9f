"""The COG training loop: one CPU process, or data-parallel over GPUs / nodes with PyTorch DDP (``torchrun``).

Per optimiser step (paper Sec. 4.1: Adam, lr 1e-4, batch 32):

1. ``accum_steps`` micro-batches of collated pair dicts are read from this rank's shard split
   (:class:`cogpose.train.data.PairStream`); the global batch is ``batch_size`` = per-rank micro-batch x
   ``world_size`` x ``accum_steps``;
2. the frozen image backbone turns ``{s}_image`` + ``{s}_uv`` into ``{s}_feats`` under ``no_grad``;
3. ``COG.forward`` + :func:`cogpose.losses.compute_losses` under autocast (bf16, or fp16 with a GradScaler) on
   GPU, fp32 on CPU; backward (DDP all-reduces the gradients; ``no_sync`` on non-final micro-batches);
4. gradient-norm clipping, Adam step (skipped when the gradient is not finite), warmup + cosine LR schedule.

Logged every step to ``metrics.csv`` and TensorBoard: every loss term, the diagnostics (mean confidence, ENT,
Delta-Marginal), the training-batch rotation/translation error against GT where known (monitoring only: the
unsupervised loss never sees GT), lr, grad norm, throughput. Validation on held-out shards every ``val_every``
steps (:mod:`cogpose.train.validate`). Checkpoints every ``ckpt_every`` steps, at the end and on SIGTERM/SIGINT
(:mod:`cogpose.train.checkpoint`); ``resume=True`` continues from the run folder's latest checkpoint with the same
model, optimiser, scheduler, scaler, RNG and data position.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import signal
import time
import warnings
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch

from cogpose.errors import CheckpointError, InputError
from cogpose.features.described import append_described
from cogpose.features.inplane import InPlaneSearch, choose_in_batch
from cogpose.geometry.transforms import invert_rt, make_transform, pose_errors
from cogpose.train import distributed as D
from cogpose.train.checkpoint import (
    capture_rng_state,
    find_resume_checkpoint,
    load_training_checkpoint,
    restore_rng_state,
    save_training_checkpoint,
)
from cogpose.train.data import PairStream, stream_seed
from cogpose.train.logging import RunLogger
from cogpose.train.validate import (
    add_features,
    autocast_context,
    batch_to_device,
    final_pose,
    format_summary,
    match_inlier_ratio,
    validate_model,
)

#: defaults of the run config; ``model`` is filled with :data:`cogpose.model.default_conf` by
#: :func:`default_config`.
TRAIN_DEFAULTS: dict[str, Any] = {
    "run": {"dir": "runs/cog", "seed": 0},
    "data": {
        "train": [],  # shard folders: "path" or {path, weight, fraction}
        "val": [],  # held-out shard folders (validation)
        "fraction": 1.0,  # data fraction of every training source (supplementary Tab. 1)
        "num_workers": 2,
        "prefetch_factor": 2,
        "shuffle": True,
        "mix_stop": "all",  # several sources: "all" (every source once) or "first" (stop at first exhausted)
        "reader": {},  # extra keyword arguments of cogpose.data.shards.ShardPairDataset
        # pairs from per-view caches of points + frozen backbone features (cogpose.data.view_cache; build them
        # with `cogpose cache-views SHARDS`): no image decoding and no backbone pass per step
        "cache": {
            "enabled": False,
            "pairs_per_epoch": 4000,  # training pairs per epoch and rank
            "val_pairs": 200,  # fixed validation pairs (all rotation bins)
            "bin_weights": [1.0, 1.0, 1.0, 1.0, 1.0],  # GT rotation bins 0-30, 30-60, 60-90, 90-120, 120-180
            "max_rotation_deg": 180.0,
            "curriculum": [],  # [[pair_index, max_deg], ...]: max_rotation_deg from that global pair index on
            # label-free training pairs (cogpose adapt): any two views of an object, no T_q_r in the batch, so no
            # loss term can see a pose; validation pairs keep their GT (monitoring only)
            "ignore_poses": False,
            # with ignore_poses: > 0 pairs only views at most this many places apart in capture order (a video's
            # nearby frames; CachedPairDataset.max_index_gap); 0 = any two views of the object
            "max_index_gap": 0,
            # with ignore_poses: label-free pose targets composed along captures (a file of
            # `python -m cogpose.train.pose_graph`): only their pairs, binned by the targets' own rotation, with
            # the target as T_q_r; "" = none
            "pose_graph": "",
            # each sample also carries its views' stored points (CachedPairDataset.stored_points): what a point
            # descriptor read from the base backbone's cache describes; set by train.tune_descriptor
            "stored_points": False,
            # in-plane rotation search (cogpose.features.inplane): K > 1 reads, beside each cache, the caches of the
            # crops rotated by 360 k / K deg (`cogpose cache-views SHARDS --roll DEG`), and the query of every pair
            # gets the rotation whose matches agree on one pose, as the estimator's `inplane=K` does
            "inplane": 1,
        },
    },
    "backbone": {"name": "xfeat_mnv2"},  # cogpose.features.build_backbone(name, **rest)
    "model": {},  # cogpose.model.COG conf (defaults: cogpose.model.default_conf)
    "loss": {},  # cogpose.losses conf (defaults: cogpose.losses.default_loss_conf)
    "train": {
        "device": "auto",  # auto | cpu | cuda | cuda:N
        "backend": "auto",  # auto: nccl on GPU, gloo on CPU
        "batch_size": 32,  # global batch (paper)
        "accum_steps": 1,
        "max_steps": 0,  # 0: epochs x steps_per_epoch
        "epochs": 3,  # paper: 3 epochs
        "steps_per_epoch": 0,  # 0: from the reader's length when it knows it
        "optimizer": "adam",  # adam | adamw
        "lr": 1.0e-4,  # paper
        "weight_decay": 0.0,
        "betas": [0.9, 0.999],
        "eps": 1.0e-8,
        "schedule": "cosine",  # cosine | constant | linear
        "warmup_steps": 0,
        "warmup_start": 0.01,  # lr factor at step 0 of the warmup
        "min_lr_ratio": 0.01,  # final lr = lr x min_lr_ratio (cosine / linear)
        "grad_clip": 1.0,  # max grad norm (0 = off)
        "precision": "auto",  # auto (bf16 on GPU if supported else fp16; fp32 on CPU) | fp32 | bf16 | fp16
        "find_unused_parameters": True,  # ablations switch parts of the model off
        "threads": 0,  # torch.set_num_threads (0 = leave)
        # torch.compile the network (forward + backward): +6 % on this CPU after minutes of compiling (README,
        # bench_train_throughput --compile); off in every recipe
        "compile": False,
        # estimator checkpoint (e.g. src/cogpose/assets/cog_default.pt) whose weights start a new run (warm
        # start; its model conf must match model). Ignored when resuming: the run's own checkpoint wins.
        "init_from": "",
        # pseudo-pose self-training (label-free; an extension of the paper's EM-like pseudo labels, see
        # configs/train_cpu_unsup.yaml): every step, the estimator's hypotheses + verification + ICP polish
        # (cogpose.estimator; ICP on the pair's own points, no free-space test: the cache holds no images) turn
        # the current network's plans into a pose per
        # pair, with no GT; pairs whose verification score is >= min_score get it as their T_q_r for the losses
        # (loss.supervised / gamma_match / conf_label: gt_overlap then read the pseudo pose), the others none.
        # The batch's own GT is removed before and only used for monitoring (pseudo_err_deg, rot_err_deg).
        # geo_hypotheses: FPFH hypotheses of the estimator (post.geo_hypotheses) for the pseudo poses; 0 = none, as
        # when cog_unsupervised was trained (the estimator's default became 256 later)
        # max_angle_deg: accept only poses whose own rotation is at most this (label-free: the estimate says the
        # views are near; benchmarks/diag_pseudo_pose.py measures what a filter keeps); 180 = no such filter
        "pseudo_pose": {"enabled": False, "min_score": 0.6, "n_hypotheses": 128, "polish": True, "geo_hypotheses": 0,
                        "max_angle_deg": 180.0},
        # parameter-name prefixes to train (e.g. [coarse.conf_head, fine.conf_head] to adapt only the confidence
        # heads); every other model parameter is frozen. Empty: train everything.
        "trainable": [],
        # train a point-described backbone's descriptor (backbone.point_descriptor, a geometry-only one) together
        # with the network, through the network's own losses, instead of keeping the weights it was trained with
        # alone (InfoNCE, cogpose.train.descriptor). Reads the base backbone's view cache (data.train, e.g.
        # cache_xfeat_mnv2) and describes each view from its stored points every step; data.cache.stored_points
        # is then set. The descriptor's weights are saved in the training checkpoints and go into the exported
        # estimator checkpoint; an init_from checkpoint that embeds a descriptor starts it from those weights.
        "tune_descriptor": False,
        "descriptor_lr_scale": 1.0,  # the descriptor's lr = train.lr x this
        # a planned stop: end (with a checkpoint, resumable, as a stop request would) once this step is reached,
        # while the lr schedule still runs over max_steps (0 = off). Reproduces a run that was stopped early.
        "stop_at": 0,
        "deterministic": False,
        "log_every": 1,
        "ckpt_every": 500,
        "keep_last": 3,
        "keep_every": 0,
        "val_every": 0,  # 0 = only at the end (when data.val is set)
        "val_pairs": 256,
        "val_batch_size": 8,
        "progress": True,
        "tensorboard": True,
        "max_nonfinite": 100,  # abort after this many consecutive skipped steps
        "ddp_timeout_s": 1800,
    },
    # path: write the estimator checkpoint here at the end. inference: the sampling its estimator uses by default
    # ({n_fine, n_coarse, image_size}; empty: the training sampling, data.reader), e.g. the paper's 1024 / 256
    # points for a network trained on 512 / 128 (configs/train_cpu_wide_cont.yaml says why)
    "export": {"path": "", "inference": {}},
}


def default_config() -> dict[str, Any]:
    """Training defaults with the model's own defaults under ``model`` (so ``model.x=..`` overrides validate)."""
    cfg = copy.deepcopy(TRAIN_DEFAULTS)
    from cogpose.losses import default_loss_conf
    from cogpose.model import default_conf

    cfg["model"] = copy.deepcopy(dict(default_conf))
    cfg["loss"] = copy.deepcopy(dict(default_loss_conf))
    return cfg


#: sections whose keys are free-form (passed through to another component)
_FREE_SECTIONS = ("backbone", "data.reader", "export.inference")


def check_keys(cfg: Mapping[str, Any], ref: Mapping[str, Any], prefix: str = "") -> None:
    """Raise :class:`InputError` on config keys that the defaults do not know (typos in YAML files)."""
    for k, v in cfg.items():
        name = f"{prefix}{k}"
        if name in _FREE_SECTIONS:
            continue
        if k not in ref:
            known = ", ".join(sorted(map(str, ref)))
            raise InputError(f"config key '{name}' is unknown (known at this level: {known})")
        if isinstance(v, Mapping) and isinstance(ref[k], Mapping) and ref[k]:
            check_keys(v, ref[k], name + ".")


def load_run_config(paths: str | Path | list[str | Path], overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """Defaults <- each YAML file in turn (later files are deltas on earlier ones) <- ``key=value`` overrides."""
    from cogpose.config import apply_overrides, deep_merge, load_yaml

    if isinstance(paths, (str, Path)):
        paths = [paths]
    defaults = default_config()
    cfg = copy.deepcopy(defaults)
    for p in paths:
        cfg = deep_merge(cfg, load_yaml(p))
    check_keys(cfg, defaults)
    return apply_overrides(cfg, list(overrides), strict=True)


# --------------------------------------------------------------------------------------------------- schedule
class LRSchedule:
    """LR factor of step ``s``: linear warmup from ``warmup_start`` to 1, then cosine / linear decay to
    ``min_ratio`` at ``total`` (or constant). A picklable callable for ``LambdaLR``."""

    def __init__(self, kind: str, total: int, warmup: int = 0, warmup_start: float = 0.01, min_ratio: float = 0.0):
        if kind not in ("cosine", "constant", "linear"):
            raise InputError(f"train.schedule: '{kind}' is not cosine, constant or linear")
        self.kind, self.total, self.warmup = kind, max(int(total), 1), max(int(warmup), 0)
        self.warmup_start, self.min_ratio = float(warmup_start), float(min_ratio)

    def __call__(self, step: int) -> float:
        if self.warmup > 0 and step < self.warmup:
            return self.warmup_start + (1.0 - self.warmup_start) * step / self.warmup
        if self.kind == "constant":
            return 1.0
        span = max(self.total - self.warmup, 1)
        p = min(max(step - self.warmup, 0) / span, 1.0)
        if self.kind == "linear":
            return 1.0 - (1.0 - self.min_ratio) * p
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * p))


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> bf16 (or fp16 without bf16 support) on CUDA, fp32 on CPU; validates explicit choices."""
    p = str(precision).lower()
    if p == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        return "fp32"
    if p not in ("fp32", "bf16", "fp16"):
        raise InputError(f"train.precision: '{precision}' is not auto, fp32, bf16 or fp16")
    if p == "fp16" and device.type != "cuda":
        raise InputError("train.precision: fp16 needs a CUDA device (use fp32 or bf16 on CPU)")
    return p


# --------------------------------------------------------------------------------------------------- builders
def build_backbone(cfg: Mapping[str, Any], device: torch.device) -> torch.nn.Module | None:
    """The frozen image backbone of the run (eval mode, no gradients)."""
    from cogpose.features import build_backbone as _build

    opts = dict(cfg)
    name = opts.pop("name", "xfeat_mnv2")
    bb = _build(name, **opts)
    bb.eval()
    for p in bb.parameters():
        p.requires_grad_(False)
    return bb.to(device)


def build_model(cfg: Mapping[str, Any], device: torch.device) -> torch.nn.Module:
    from cogpose.model import COG

    return COG(dict(cfg)).to(device)


def cached_post_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """A training batch (no images, no denser clouds) made ready for :meth:`~cogpose.inference.post.PostProcessor.from_network`: the ICP polish
    and the FPFH hypotheses run on the pair's own points when there are no denser ones."""
    post_batch = dict(batch)
    for side in ("q", "r"):
        post_batch.setdefault(f"{side}_dense", batch[f"{side}_points"])
        post_batch.setdefault(f"{side}_dense_valid", batch[f"{side}_valid"])
    return post_batch


def freeze_except(model: torch.nn.Module, prefixes: list[str] | tuple[str, ...]) -> None:
    """``train.trainable``: freeze every parameter whose name starts with none of ``prefixes`` (empty: no-op).

    A prefix that matches nothing is an error (a typo would otherwise freeze the whole model silently)."""
    prefixes = [str(p) for p in prefixes]
    if not prefixes:
        return
    named = list(model.named_parameters())
    for pre in prefixes:
        if not any(n.startswith(pre) for n, _ in named):
            heads = sorted({n.split(".")[0] + "." + n.split(".")[1] for n, _ in named if n.count(".") >= 1})
            raise InputError(f"train.trainable: '{pre}' matches no model parameter (e.g. {', '.join(heads[:8])})")
    for name, p in named:
        p.requires_grad_(any(name.startswith(pre) for pre in prefixes))


def make_optimizer(model: torch.nn.Module, tcfg: Mapping[str, Any],
                   extra: list[torch.nn.Parameter] | tuple[torch.nn.Parameter, ...] = (),
                   extra_lr_scale: float = 1.0) -> torch.optim.Optimizer:
    """Adam / AdamW over ``model``'s trainable parameters and, as a second group at ``lr x extra_lr_scale``, the
    parameters ``extra`` (a descriptor trained with the network). Each group holds its ``lr_scale``."""
    params: Any = [p for p in model.parameters() if p.requires_grad]
    if extra:
        params = [{"params": params, "lr_scale": 1.0},
                  {"params": list(extra), "lr": float(tcfg["lr"]) * float(extra_lr_scale), "lr_scale": float(extra_lr_scale)}]  # fmt: skip
    kind = str(tcfg["optimizer"]).lower()
    kw = dict(lr=float(tcfg["lr"]), betas=tuple(float(b) for b in tcfg["betas"]), eps=float(tcfg["eps"]),
              weight_decay=float(tcfg["weight_decay"]))
    if kind == "adam":
        return torch.optim.Adam(params, **kw)
    if kind == "adamw":
        return torch.optim.AdamW(params, **kw)
    raise InputError(f"train.optimizer: '{kind}' is not adam or adamw")


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def _float_terms(terms: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for k, v in terms.items():
        if torch.is_tensor(v):
            if v.numel() != 1:
                continue
            v = v.detach().float().item()
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[k] = float(v)
    return out


# --------------------------------------------------------------------------------------------------- trainer
class Trainer:
    """Owns one rank's share of a training run (see the module docstring)."""

    def __init__(self, cfg: Mapping[str, Any], run_dir: str | Path | None = None, resume: bool = False):
        self.cfg = copy.deepcopy(dict(cfg))
        self.run_dir = Path(run_dir or self.cfg["run"]["dir"])
        self.cfg["run"]["dir"] = str(self.run_dir)
        self.resume = resume
        self.tcfg = self.cfg["train"]
        self._stop_signal: int | None = None

    # ---------------------------------------------------------------------------------------------- setup
    def _setup(self) -> None:
        t = self.tcfg
        if int(t.get("threads", 0)) > 0:
            torch.set_num_threads(int(t["threads"]))
        if t.get("deterministic"):
            torch.use_deterministic_algorithms(True, warn_only=True)
        self.dist = D.setup(t["device"], t["backend"], float(t["ddp_timeout_s"]))
        self.device = self.dist.device
        self.precision = resolve_precision(t["precision"], self.device)
        world, accum = self.dist.world_size, int(t["accum_steps"])
        gb = int(t["batch_size"])
        if accum < 1 or gb % (world * accum) != 0:
            raise InputError(
                f"train.batch_size: {gb} is not divisible by world_size x accum_steps = {world} x {accum}"
            )
        self.micro_bs = gb // (world * accum)
        self.accum = accum
        seed = int(self.cfg["run"]["seed"])
        torch.manual_seed(stream_seed(seed, -1, self.dist.rank))
        import random

        import numpy as np

        random.seed(stream_seed(seed, -2, self.dist.rank))
        np.random.seed(stream_seed(seed, -3, self.dist.rank) % (2**32))

        self.backbone = build_backbone(self.cfg["backbone"], self.device)
        self._desc_params = self._tunable_descriptor()
        self._inplane = InPlaneSearch(angles=int(self.cfg["data"].get("cache", {}).get("inplane", 1) or 1))
        self._check_feature_dim()
        model = build_model(self.cfg["model"], self.device)
        if t.get("init_from") and not self.resume:
            self._init_from(model, str(t["init_from"]))
        freeze_except(model, t.get("trainable") or [])
        self.model = model
        bname = str(self.cfg["backbone"].get("name", "xfeat_mnv2"))
        self._pseudo = None
        # an override may replace the whole section: missing entries keep their defaults
        pp = {**TRAIN_DEFAULTS["train"]["pseudo_pose"], **dict(t.get("pseudo_pose") or {})}
        if pp["enabled"]:
            from cogpose.estimator import PoseEstimator

            # the estimator only lends its hypotheses + verification (its postprocessor) to the training model's outputs
            self._pseudo = PoseEstimator(
                model, self.backbone, device=self.device, backbone_name=bname,
                post={"polish": bool(pp["polish"]), "n_hypotheses": int(pp["n_hypotheses"]),
                      "geo_hypotheses": int(pp["geo_hypotheses"]),
                      "early_exit": 0.0},  # one stage, as the recipes' pseudo poses were made and measured
                seed=seed,
            )  # fmt: skip
            self._pseudo_min = float(pp["min_score"])
            self._pseudo_max_angle = float(pp["max_angle_deg"])
        self.optimizer = make_optimizer(model, t, self._desc_params, float(t["descriptor_lr_scale"]))
        self.stream = PairStream(
            self.cfg["data"], "train", self.micro_bs, self.dist.rank, world, seed,
            pin_memory=self.device.type == "cuda", backbone_name=bname,
        )  # fmt: skip
        self.max_steps = self._total_steps()
        self.schedule = LRSchedule(
            str(t["schedule"]), self.max_steps, int(t["warmup_steps"]), float(t["warmup_start"]), float(t["min_lr_ratio"])
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.schedule)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.precision == "fp16")
        self.step = 0
        self.data_state = {"epoch": 0, "batches": 0}
        self.nonfinite_total = 0
        resume_step = None
        if self.resume:
            resume_step = self._load_resume()
        if self.dist.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.ddp = DDP(
                model,
                device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=bool(t["find_unused_parameters"]),
            )
        else:
            self.ddp = model
        if t.get("compile"):
            self.ddp = torch.compile(self.ddp)
        self.logger = RunLogger(
            self.run_dir, enabled=self.dist.is_main, tensorboard=bool(t["tensorboard"]), resume_step=resume_step
        )
        self.val_stream = None
        if self.cfg["data"].get("val"):
            self.val_stream = PairStream(
                {**self.cfg["data"], "shuffle": False}, "val", int(t["val_batch_size"]), self.dist.rank, world, seed,
                backbone_name=bname,
            )
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            with open(self.run_dir / "config.json", "w") as f:
                json.dump(self.cfg, f, indent=2, default=str)
            try:
                import yaml

                with open(self.run_dir / "config.yaml", "w") as f:
                    yaml.safe_dump(json.loads(json.dumps(self.cfg, default=str)), f, sort_keys=False)
            except ImportError:  # pragma: no cover - yaml is in the data extra
                pass

    def _tunable_descriptor(self) -> list[torch.nn.Parameter]:
        """``train.tune_descriptor``: the backbone's descriptor parameters, made trainable (else ``[]``)."""
        if not self.tcfg.get("tune_descriptor"):
            return []
        desc = getattr(self.backbone, "descriptor", None)
        if desc is None or not getattr(self.backbone, "needs_points", False):
            raise InputError("train.tune_descriptor: the backbone has no point descriptor (set backbone.point_descriptor)")
        if getattr(self.backbone, "fuses", False):
            raise InputError("train.tune_descriptor: only a geometry-only descriptor (d_in 0) can be trained with the "
                             "network: a fused one reads base features the view cache keeps only at the drawn points")
        cache = self.cfg["data"].setdefault("cache", {})
        if not cache.get("enabled"):
            raise InputError("train.tune_descriptor: needs the view cache (data.cache.enabled: true)")
        cache["stored_points"] = True
        params = list(desc.parameters())
        for p in params:
            p.requires_grad_(True)
        return params

    def _init_from(self, model: torch.nn.Module, path: str) -> None:
        """``train.init_from``: a checkpoint path or the name of a known one (``cog_ship45``: checkpoints/ of a
        checkout, :func:`~cogpose.inference.checkpoint.resolve_checkpoint`)."""
        from cogpose.inference.checkpoint import load_checkpoint, resolve_checkpoint

        ckpt = load_checkpoint(resolve_checkpoint(path))
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as exc:
            raise InputError(f"train.init_from: '{path}' does not fit model ({exc})") from exc
        if ckpt["backbone"] != self.cfg["backbone"].get("name"):
            raise InputError(f"train.init_from: '{path}' was trained with backbone '{ckpt['backbone']}', "
                             f"the run uses '{self.cfg['backbone'].get('name')}'")
        embedded = (ckpt.get("backbone_opts") or {}).get("point_descriptor")
        if self._desc_params and isinstance(embedded, Mapping):  # the descriptor the network was trained with
            from cogpose.features.point_descriptor import descriptor_payload

            try:
                self.backbone.descriptor.load_state_dict(descriptor_payload(embedded)["model"])
            except RuntimeError as exc:
                raise InputError(f"train.init_from: '{path}': its descriptor does not fit backbone.point_descriptor "
                                 f"({exc})") from exc

    def _check_feature_dim(self) -> None:
        """Make the model's feature input width agree with the backbone's ``.dim``."""
        dim = int(getattr(self.backbone, "dim", 0))
        mcfg = self.cfg["model"]
        for key in ("feat_dim", "d_f", "feature_dim"):
            if key in mcfg:
                if mcfg[key] in (None, 0, -1, "auto"):
                    mcfg[key] = dim
                elif int(mcfg[key]) != dim:
                    raise InputError(
                        f"model.{key}={mcfg[key]} does not match backbone '{self.cfg['backbone'].get('name')}' "
                        f"which gives {dim}-dimensional features"
                    )
                return

    def _total_steps(self) -> int:
        t = self.tcfg
        if int(t["max_steps"]) > 0:
            return int(t["max_steps"])
        spe = int(t["steps_per_epoch"])
        if spe <= 0:
            n = self.stream.length()
            if n is None:
                raise InputError(
                    "train.max_steps: the shard reader cannot tell the epoch length; set train.max_steps or "
                    "train.steps_per_epoch"
                )
            spe = max(n // self.accum, 1)
        return int(t["epochs"]) * spe

    def _load_resume(self) -> int | None:
        ckpt_dir = self.run_dir / "checkpoints"
        path = find_resume_checkpoint(ckpt_dir)
        if path is None:
            if self.dist.is_main:
                print(f"cogpose train: no checkpoint in {ckpt_dir}; starting a new run")
            return None
        state = load_training_checkpoint(path, map_location="cpu")
        try:
            self.model.load_state_dict(state["model"])
        except RuntimeError as exc:
            raise CheckpointError(f"checkpoint '{path}': model weights do not fit this config ({exc})") from exc
        if self._desc_params:
            if state.get("descriptor") is None:
                raise CheckpointError(f"checkpoint '{path}': no descriptor weights, but train.tune_descriptor is on")
            self.backbone.descriptor.load_state_dict(state["descriptor"]["model"])
        try:
            self.optimizer.load_state_dict(state["optimizer"])
        except ValueError as exc:
            raise CheckpointError(f"checkpoint '{path}': its optimiser state does not fit this run's parameter "
                                  f"groups (train.tune_descriptor changed?): {exc}") from exc
        if state.get("scheduler") is not None:
            sched = dict(state["scheduler"])
            # the schedule follows the (possibly edited) config, not the pickled one
            sched["lr_lambdas"] = [None] * len(self.optimizer.param_groups)
            self.scheduler.load_state_dict(sched)
        if state.get("scaler") is not None and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.nonfinite_total = int(state.get("nonfinite_total", 0))
        rank, world = self.dist.rank, self.dist.world_size
        data, rngs = state.get("data") or [], state.get("rng") or []
        if state.get("world_size", 1) == world and rank < len(data):
            self.data_state = dict(data[rank])
            if rank < len(rngs):
                restore_rng_state(rngs[rank])
        else:
            # another world size: exact replay is impossible; start a fresh epoch after the furthest one
            epoch = max((d["epoch"] for d in data), default=0) + 1
            self.data_state = {"epoch": epoch, "batches": 0}
            torch.manual_seed(stream_seed(int(self.cfg["run"]["seed"]), 10_000 + self.step, rank))
            if self.dist.is_main:
                warnings.warn(
                    f"resuming a {state.get('world_size', 1)}-process run with {world} processes: data continue "
                    f"at epoch {epoch}, RNG re-seeded",
                    stacklevel=2,
                )
        # the lr of the restored step under the current schedule
        last = self.scheduler.last_epoch
        self.scheduler.base_lrs = [float(self.tcfg["lr"]) * float(g.get("lr_scale", 1.0)) for g in self.optimizer.param_groups]
        lrs = [base * self.schedule(last) for base in self.scheduler.base_lrs]
        for g, lr in zip(self.optimizer.param_groups, lrs):
            g["lr"] = lr
        self.scheduler._last_lr = lrs
        if self.dist.is_main:
            print(f"cogpose train: resumed from {path} at step {self.step} (epoch {self.data_state['epoch']}, "
                  f"{self.data_state['batches']} batches into it)")
        return self.step

    # ---------------------------------------------------------------------------------------------- state
    def save(self) -> Path | None:
        """Collective: gather every rank's RNG + data position, rank 0 writes the checkpoint atomically."""
        rngs = D.all_gather_object(capture_rng_state())
        datas = D.all_gather_object(dict(self.data_state))
        path = None
        if self.dist.is_main:
            state = {
                "model": _unwrap(self.model).state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
                "step": self.step,
                "max_steps": self.max_steps,
                "world_size": self.dist.world_size,
                "data": datas,
                "rng": rngs,
                "nonfinite_total": self.nonfinite_total,
                "config": self.cfg,
            }
            if self._desc_params:
                from cogpose.features.point_descriptor import descriptor_dict

                state["descriptor"] = descriptor_dict(self.backbone.descriptor, {"tuned_to_step": self.step})
            path = save_training_checkpoint(
                self.run_dir / "checkpoints", state, int(self.tcfg["keep_last"]), int(self.tcfg["keep_every"])
            )
        D.barrier()
        return path

    # ---------------------------------------------------------------------------------------------- loop
    def _batches(self):
        """Endless micro-batches of this rank, advancing epochs; keeps ``data_state`` up to date."""
        while True:
            epoch, skip = self.data_state["epoch"], self.data_state["batches"]
            got = 0
            for batch in self.stream.epoch_batches(epoch, skip):
                got += 1
                self.data_state = {"epoch": epoch, "batches": skip + got}
                yield batch
            if got == 0 and skip == 0:
                raise InputError(
                    f"data.train: rank {self.dist.rank} got no batch of {self.micro_bs} pairs in epoch {epoch} "
                    "(too few shards/pairs for this world size and batch size?)"
                )
            self.data_state = {"epoch": epoch + 1, "batches": 0}

    def _forward_loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float], dict[str, Any]]:
        from cogpose.losses import compute_losses

        with autocast_context(self.device, self.precision):
            if "q_feats_rolled" in batch:  # data.cache.inplane: the query at the chosen in-plane rotation
                choose_in_batch(batch, self._inplane)
            if self._desc_params:  # the descriptor's columns with gradients (add_features then leaves them)
                append_described(batch, self.backbone)
            add_features(batch, self.backbone)
            out = self.ddp(batch)
            loss_batch, pseudo_terms = (batch, {}) if self._pseudo is None else self._pseudo_batch(out, batch)
            loss, terms = compute_losses(out, loss_batch, self.cfg["loss"])
        terms = _float_terms(terms)
        terms.update(pseudo_terms)
        if "T_q_r" in batch and bool(batch.get("has_gt", torch.ones(1)).all()):
            terms["inlier_ratio"] = float(match_inlier_ratio(out, batch).mean())
        return loss, terms, out

    def _pseudo_batch(self, out: Mapping[str, Any], batch: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
        """``train.pseudo_pose``: the batch for the losses, with the estimator's pose (no GT) as ``T_q_r`` on the
        pairs it verifies with a score >= ``min_score``; monitoring terms (GT used only there)."""
        post_batch = cached_post_batch(batch)
        from cogpose.geometry.transforms import rotation_error_deg

        with torch.no_grad():
            R_rq, t_rq, score, _ = self._pseudo.postprocessor.from_network(out, post_batch)
            R_qr, t_qr = invert_rt(R_rq, t_rq)
        accept = score >= self._pseudo_min
        if self._pseudo_max_angle < 180.0:
            eye = torch.eye(3, dtype=R_qr.dtype, device=R_qr.device).expand_as(R_qr)
            accept = accept & (rotation_error_deg(eye, R_qr) <= self._pseudo_max_angle)
        loss_batch = {k: v for k, v in batch.items() if k not in ("T_q_r", "has_gt")}
        loss_batch["T_q_r"] = make_transform(R_qr, t_qr).float()
        loss_batch["has_gt"] = accept
        terms = {"pseudo_score": float(score.mean()), "pseudo_accept": float(accept.float().mean())}
        if "T_q_r" in batch:
            rot, _ = pose_errors(make_transform(R_qr.float(), t_qr.float()), batch["T_q_r"])
            terms["pseudo_err_deg"] = float(rot.mean())
            if bool(accept.any()):
                terms["pseudo_err_accepted_deg"] = float(rot[accept].mean())
        return loss_batch, terms

    def _handle_signal(self, signum: int, _frame: Any) -> None:
        self._stop_signal = signum

    def run(self) -> dict[str, Any]:
        """Train to ``max_steps``; returns a summary dict (final step, last losses, validation)."""
        self._setup()
        try:
            return self._run()
        finally:
            self.logger.close()
            D.cleanup()

    def _run(self) -> dict[str, Any]:
        t = self.tcfg
        old_handlers = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                old_handlers[sig] = signal.signal(sig, self._handle_signal)
            except ValueError:  # not the main thread
                pass
        main = self.dist.is_main
        bar = None
        if main and t["progress"]:
            from tqdm import tqdm

            bar = tqdm(total=self.max_steps, initial=self.step, desc="train", dynamic_ncols=True, unit="step")
        ckpt_every, val_every, log_every = int(t["ckpt_every"]), int(t["val_every"]), max(int(t["log_every"]), 1)
        grad_clip = float(t["grad_clip"])
        self.model.train()
        batches = self._batches()
        last_terms: dict[str, float] = {}
        self._consecutive_bad = 0
        val_summary: dict[str, float] | None = None
        t_run = time.time()
        interrupted = False
        try:
            stop_at = int(t.get("stop_at") or 0)
            planned = lambda: 0 < stop_at <= self.step < self.max_steps  # noqa: E731
            while self.step < self.max_steps and not planned():
                t0 = time.perf_counter()
                sums, gt_stats, t_data, n_pairs = self._accumulate(batches)
                gnorm_f = self._optimizer_step(grad_clip)
                self.scheduler.step()
                self.step += 1
                vals = self._step_metrics(sums, gt_stats, n_pairs, gnorm_f, t0, t_data)
                last_terms = vals
                self._report(vals, bar, main, log_every)
                # ---- validation, checkpoint, stop request
                if self.val_stream is not None and val_every > 0 and self.step % val_every == 0 and self.step < self.max_steps:
                    val_summary = self.validate()
                stop = D.any_true(self._stop_signal is not None, self.device if self.dist.backend == "nccl" else torch.device("cpu"))
                if (ckpt_every > 0 and self.step % ckpt_every == 0) or stop:
                    self.save()
                if stop:
                    interrupted = True
                    if main:
                        print(f"\ncogpose train: stop requested; checkpoint written at step {self.step}; "
                              "continue with --resume")
                    break
            if not interrupted and planned():
                interrupted = True
                self.save()
                if main:
                    print(f"cogpose train: train.stop_at: stopped at step {self.step} of {self.max_steps}; "
                          "continue with --resume and a later (or no) train.stop_at")
            if not interrupted:
                self.save()
                if self.val_stream is not None:
                    val_summary = self.validate()
                self._export()
        finally:
            if bar is not None:
                bar.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        return {
            "step": self.step,
            "max_steps": self.max_steps,
            "interrupted": interrupted,
            "last": last_terms,
            "val": val_summary,
            "wall_s": time.time() - t_run,
            "run_dir": str(self.run_dir),
        }

    def _accumulate(self, batches: Iterator[dict]) -> tuple[dict[str, float], torch.Tensor, float, int]:
        """Forward + backward of ``accum`` micro-batches -> (mean loss terms, GT error sums ``[3]``, data time, pairs)."""
        sums: dict[str, float] = {}
        gt_stats = torch.zeros(3, dtype=torch.float64)
        t_data = 0.0
        self.optimizer.zero_grad(set_to_none=True)
        n_pairs = 0
        for micro in range(self.accum):
            td = time.perf_counter()
            batch = next(batches)
            batch = batch_to_device(batch, self.device)
            t_data += time.perf_counter() - td
            n_pairs += int(batch["q_points"].shape[0])
            sync = micro == self.accum - 1 or not self.dist.distributed
            ctx = self.ddp.no_sync() if not sync else contextlib.nullcontext()
            with ctx:
                loss, terms, out = self._forward_loss(batch)
                self.scaler.scale(loss / self.accum).backward()
            terms.setdefault("loss", float(loss.detach().float().item()))
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v / self.accum
            gt_stats += self._gt_errors(out, batch)
        return sums, gt_stats, t_data, n_pairs

    def _optimizer_step(self, grad_clip: float) -> float:
        """Unscale, clip and apply the gradients (a non-finite gradient skips the step) -> the gradient norm.

        Raises FloatingPointError after more than ``train.max_nonfinite`` consecutive non-finite steps."""
        self.scaler.unscale_(self.optimizer)
        params = [p for p in self.model.parameters() if p.grad is not None]
        desc = [p for p in self._desc_params if p.grad is not None]
        if desc and self.dist.distributed:  # outside DDP: average its gradients over the ranks here
            D.average_gradients(desc)
        params += desc
        if grad_clip > 0:
            gnorm = torch.nn.utils.clip_grad_norm_(params, grad_clip, error_if_nonfinite=False)
        else:
            gnorm = torch.linalg.vector_norm(torch.stack([p.grad.detach().norm() for p in params])) if params else torch.zeros(())
        gnorm_f = float(gnorm)
        finite = math.isfinite(gnorm_f)
        if self.scaler.is_enabled():
            self.scaler.step(self.optimizer)  # skips by itself on inf/nan
            self.scaler.update()
        elif finite:
            self.optimizer.step()
        if not finite:
            self.nonfinite_total += 1
            self._consecutive_bad += 1
            if self._consecutive_bad > int(self.tcfg["max_nonfinite"]):
                raise FloatingPointError(
                    f"{self._consecutive_bad} consecutive steps with a non-finite gradient (step {self.step}); "
                    "lower train.lr or use train.precision=fp32"
                )
        else:
            self._consecutive_bad = 0
        return gnorm_f

    def _step_metrics(self, sums: dict[str, float], gt_stats: torch.Tensor, n_pairs: int, gnorm_f: float, t0: float,
                      t_data: float) -> dict[str, float]:
        """The step's logged values, averaged over the ranks (terms that only some ranks have, e.g. GT monitoring,
        over the ranks that have them); ``t0``: the step's start (``time.perf_counter``)."""
        keys = sorted(sums)
        if self.dist.distributed:
            keys = sorted({k for ks in D.all_gather_object(keys) for k in ks})
        present = [1.0 if k in sums else 0.0 for k in keys]
        vec = torch.tensor(
            [sums.get(k, 0.0) for k in keys] + present + gt_stats.tolist() + [float(n_pairs)],
            dtype=torch.float64,
        )
        nk = len(keys)
        vec = D.all_reduce_mean(vec.to(self.device if self.dist.backend == "nccl" else "cpu")).cpu()
        vals = {
            k: (vec[i] / vec[nk + i]).item() if vec[nk + i] > 0 else float("nan") for i, k in enumerate(keys)
        }
        rs, ts, ng = vec[2 * nk: 2 * nk + 3].tolist()
        vals["rot_err_deg"] = rs / ng if ng > 0 else float("nan")
        vals["trans_err_mm"] = ts / ng if ng > 0 else float("nan")
        dt = time.perf_counter() - t0
        vals.update(
            lr=self.scheduler.get_last_lr()[0],
            grad_norm=gnorm_f,
            epoch=float(self.data_state["epoch"]),
            pairs_per_s=n_pairs * self.dist.world_size / max(dt, 1e-9),
            time_data_s=t_data,
            time_step_s=dt,
            nonfinite_steps=float(self.nonfinite_total),
        )
        if self.scaler.is_enabled():
            vals["grad_scale"] = float(self.scaler.get_scale())
        return vals

    def _report(self, vals: dict[str, float], bar: Any, main: bool, log_every: int) -> None:
        """Log the step's values (every ``log_every`` steps and at the last) and update the progress bar."""
        if main and (self.step % log_every == 0 or self.step == self.max_steps):
            self.logger.log_train(self.step, vals)
        if bar is not None:
            bar.update(1)
            post = {"loss": f"{vals.get('loss', float('nan')):.4f}"}
            if math.isfinite(vals["rot_err_deg"]):
                post["rot"] = f"{vals['rot_err_deg']:.1f}"
            post["ep"] = int(vals["epoch"])
            bar.set_postfix(post)

    def _gt_errors(self, out: Mapping[str, Any], batch: Mapping[str, Any]) -> torch.Tensor:
        """``[sum rot err deg, sum trans err mm, n]`` over the pairs of ``batch`` with GT (monitoring only)."""
        has = batch.get("has_gt")
        if has is None or "T_q_r" not in batch:
            return torch.zeros(3, dtype=torch.float64)
        has = has.reshape(-1).to(torch.bool)
        if not bool(has.any()):
            return torch.zeros(3, dtype=torch.float64)
        with torch.no_grad():
            R_rq, t_rq = final_pose(out)
            R_qr, t_qr = invert_rt(R_rq.detach().float(), t_rq.detach().float())
            rot, trans = pose_errors(make_transform(R_qr, t_qr), batch["T_q_r"])
        rot, trans = rot[has].cpu(), trans[has].cpu()
        ok = torch.isfinite(rot) & torch.isfinite(trans)
        return torch.tensor([float(rot[ok].sum()), float(trans[ok].sum()), float(ok.sum())], dtype=torch.float64)

    def validate(self) -> dict[str, float]:
        """Collective: validation on the held-out shards (each rank its split, errors gathered)."""
        assert self.val_stream is not None
        n = int(self.tcfg["val_pairs"])
        per_rank = max(math.ceil(n / self.dist.world_size), 1)
        summary = validate_model(
            _unwrap(self.model), self.backbone, self.val_stream.epoch_batches(0), precision=self.precision,
            max_pairs=per_rank, gather=True, inplane=self._inplane,
        )
        if self.dist.is_main:
            self.logger.log_val(self.step, summary)
            print(f"\n[val @ step {self.step}] {format_summary(summary)}")
        return summary

    def _export(self) -> None:
        path = str(self.cfg.get("export", {}).get("path") or "")
        if not path or not self.dist.is_main:
            return
        from cogpose.train.checkpoint import export_for_inference

        out = export_for_inference(self.run_dir / "checkpoints", path, inference=self.cfg["export"].get("inference"))
        print(f"cogpose train: exported the estimator checkpoint to {out}")


def train(cfg: Mapping[str, Any], run_dir: str | Path | None = None, resume: bool = False) -> dict[str, Any]:
    """Run (or resume) a training run; see :class:`Trainer`."""
    return Trainer(cfg, run_dir, resume).run()
