"""Label-free adaptation: fine-tune a checkpoint with COG's unsupervised losses on a user's unlabeled views.

The practical form of the paper's claim that COG trains without pose labels (Sec. 3.2): a user with RGB-D views
(and masks) of their own objects, but no poses, fine-tunes a shipped checkpoint on pairs of views of the same
object. Nothing of a pose enters the loss:

* the training pairs come from :class:`cogpose.data.view_cache.CachedPairDataset` with ``ignore_poses=True``:
  any two views of an object (drawn uniformly, the relative rotation is unknown), and the batches carry no
  ``T_q_r``;
* the loss is the paper's unsupervised one (``supervised: false``: Chamfer-RBF pose loss; ``conf_label:
  pseudo``: the pseudo confidence labels ``z = phi_cycl phi_pose phi_sem``; ``gamma_match: 0``: no GT match
  loss), whatever the checkpoint was trained with; :func:`adapt_config` refuses overrides that would need GT;
* or, with ``pseudo_pose=True`` (``--pseudo-pose``), pseudo-pose self-training (``train.pseudo_pose``): the
  estimator's hypotheses + verification + ICP on the current plans give a pose per pair, and the pairs it
  verifies well train the point-wise pose, match and overlap terms with it (the pairs still carry no GT).

Optional validation shards (``val``) with GT poses are read for monitoring only, as in training.

Data (``sources``), each one of:

* a folder of object folders of view folders, ``ROOT/<object>/<view>/{rgb.png, depth.png, mask.png,
  camera.json}`` (what ``cogpose export-view`` / ``cogpose demo --save-views`` write; ``reference_pose.json`` is
  ignored);
* a BOP-webdataset shard folder (``shard-XXXXXX.tar``, e.g. ``cogpose synth`` output): its poses are ignored;
* an existing view cache folder (``cache_meta.json``).

The per-view points and frozen backbone features are cached once under ``RUN/cache/`` (the user's folders are
not written to); the run itself is an ordinary :class:`cogpose.train.trainer.Trainer` run (checkpoints every
``ckpt_every`` steps, ``resume``, the same logs and curves), exported to ``RUN/adapted.pt`` at the end.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from cogpose.config import deep_merge
from cogpose.errors import InputError

__all__ = ["prepare_sources", "adapt_config", "adapt", "UNSUPERVISED_LOSS"]

#: the loss entries that make a run label-free (forced on top of the checkpoint's loss conf)
UNSUPERVISED_LOSS: dict[str, Any] = {"supervised": False, "gamma_match": 0.0, "conf_label": "pseudo"}
#: ``pseudo_pose=True``: the same terms as the supervised recipe, fed by the estimator's own verified poses
#: (``train.pseudo_pose``: no GT exists in the batch, ``ignore_poses`` removes it), see configs/train_cpu_unsup.yaml
PSEUDO_POSE_LOSS: dict[str, Any] = {"supervised": True, "gamma_match": 1.0, "conf_label": "gt_overlap"}


def _kind(path: Path) -> str:
    if (path / "cache_meta.json").is_file():
        return "cache"
    if any(path.glob("shard-*.tar")):
        return "shards"
    return "folders"


def prepare_sources(
    sources: Sequence[str | Path],
    run_dir: str | Path,
    backbone: Any,
    backbone_name: str,
    n_store: int = 1024,
    image_size: int = 224,
    progress: bool = True,
) -> list[Path]:
    """View caches for ``sources`` (see the module docstring), built under ``RUN/cache/<k>_<name>`` when needed
    (resumable) -> the cache folders. ``backbone`` is built lazily by calling it when it is a callable that is not
    a module (so nothing is loaded when every cache exists)."""
    import torch

    from cogpose.data.view_cache import build_folder_view_cache, build_view_cache, cache_dir_for

    if not sources:
        raise InputError("adapt: no data given (--data FOLDER: object folders of view folders, or shards)")
    out: list[Path] = []
    bb = None
    for k, src in enumerate(sources):
        path = Path(src).expanduser()
        if not path.is_dir():
            raise InputError(f"data {src}: folder not found")
        kind = _kind(path)
        if kind == "cache":
            out.append(path)
            continue
        beside = cache_dir_for(path, backbone_name)
        if kind == "shards" and (beside / "cache_meta.json").is_file():
            out.append(beside)  # built earlier by `cogpose cache-views`
            continue
        target = Path(run_dir) / "cache" / f"{k}_{path.name}"
        if bb is None:
            bb = backbone() if callable(backbone) and not isinstance(backbone, torch.nn.Module) else backbone
        if kind == "shards":
            build_view_cache(path, bb, backbone_name, out=target, n_store=n_store, image_size=image_size,
                             progress=progress)  # fmt: skip
        else:
            build_folder_view_cache(path, bb, backbone_name, target, n_store=n_store, image_size=image_size,
                                    progress=progress)  # fmt: skip
        out.append(target)
    return out


def adapt_config(
    checkpoint: str | Path,
    caches: Sequence[str | Path],
    run_dir: str | Path,
    val: Sequence[str | Path] = (),
    steps: int = 300,
    lr: float = 5e-5,
    batch_size: int = 8,
    overrides: Sequence[str] = (),
    pseudo_pose: bool = False,
) -> dict[str, Any]:
    """The trainer config of an adaptation run: the checkpoint's network, backbone, point counts and loss
    weights, the unsupervised loss (:data:`UNSUPERVISED_LOSS`), label-free pairs of ``caches``, warm start from
    ``checkpoint``; then ``overrides`` (``key=value``, as ``cogpose train``). Decisions: ``lr`` 5e-5 (a quarter of
    the shipped recipe's final-phase rate: a fine-tune, not a new run), a 20-step warm-up, cosine decay,
    checkpoints every 50 steps."""
    from cogpose.config import apply_overrides
    from cogpose.estimator import load_checkpoint, resolve_checkpoint
    from cogpose.train.trainer import check_keys, default_config

    path = resolve_checkpoint(checkpoint)
    ckpt = load_checkpoint(path)
    meta = dict(ckpt.get("meta") or {})
    loss = dict(meta.get("loss") or {})
    cfg = default_config()
    cfg = deep_merge(cfg, {
        "run": {"dir": str(run_dir), "seed": 0},
        "backbone": {"name": ckpt["backbone"], **dict(ckpt.get("backbone_opts") or {})},
        "model": dict(ckpt["model_conf"]),
        "loss": deep_merge(loss, PSEUDO_POSE_LOSS if pseudo_pose else UNSUPERVISED_LOSS),
        "data": {
            "train": [str(c) for c in caches], "val": [str(v) for v in val], "num_workers": 0,
            "reader": {"n_fine": int(meta.get("n_fine", 1024)), "n_coarse": int(meta.get("n_coarse", 256))},
            "cache": {"enabled": True, "ignore_poses": True, "pairs_per_epoch": max(int(steps) * int(batch_size), 8),
                      "val_pairs": 64},
        },
        "train": {
            "device": "auto", "init_from": str(path), "max_steps": int(steps), "lr": float(lr), "batch_size": int(batch_size),
            "warmup_steps": min(20, max(int(steps) // 10, 1)), "schedule": "cosine", "min_lr_ratio": 0.1,
            "ckpt_every": 50, "keep_last": 2, "val_every": max(int(steps) // 2, 1), "val_pairs": 64, "precision": "fp32",
            "pseudo_pose": {"enabled": bool(pseudo_pose)},
        },
        # the adapted checkpoint keeps the inference sampling its source names (meta["inference"])
        "export": {"inference": dict(meta.get("inference") or {})},
    })  # fmt: skip
    cfg = apply_overrides(cfg, list(overrides))
    check_keys(cfg, default_config())
    _check_label_free(cfg)
    return cfg


def _check_label_free(cfg: dict[str, Any]) -> None:
    loss, cache = cfg["loss"], cfg["data"]["cache"]
    # with pseudo-pose self-training the pose-reading terms read the estimator's pose (no GT is in the batch)
    want = PSEUDO_POSE_LOSS if (cfg["train"].get("pseudo_pose") or {}).get("enabled") else UNSUPERVISED_LOSS
    bad = [f"loss.{k}={loss.get(k)!r}" for k, v in want.items() if loss.get(k) != v]
    if not cache.get("ignore_poses") or not cache.get("enabled"):
        bad.append("data.cache.ignore_poses / data.cache.enabled must stay true")
    if bad:
        raise InputError(f"adapt: label-free adaptation cannot use {', '.join(bad)} (they need GT poses; use "
                         "`cogpose train` for supervised fine-tuning)")


def adapt(cfg: dict[str, Any], resume: bool = False) -> dict[str, Any]:
    """Run (or resume) an adaptation run made by :func:`adapt_config`; exports ``RUN/adapted.pt``."""
    from cogpose.train.checkpoint import export_for_inference
    from cogpose.train.trainer import train

    _check_label_free(cfg)
    summary = train(cfg, cfg["run"]["dir"], resume=resume)
    if not summary.get("interrupted"):
        summary["exported"] = str(export_for_inference(Path(cfg["run"]["dir"]), Path(cfg["run"]["dir"]) / "adapted.pt",
                                                       inference=(cfg.get("export") or {}).get("inference")))  # fmt: skip
    return summary
