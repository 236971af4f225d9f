"""The estimator's checkpoint format: :func:`save_checkpoint`, :func:`load_checkpoint`, :func:`read_checkpoint_info`.

A checkpoint is a ``torch.save`` of a dict::

    {"format": "cogpose-checkpoint", "format_version": 1, "cogpose_version": "0.1.0",
     "model_conf": {...COG conf...}, "backbone": "xfeat_mnv2", "backbone_opts": {...},
     "model": state_dict, "meta": {...free-form: training step, data, config...}}

It is readable when its ``format_version`` equals ours and its ``cogpose_version`` has the same major.minor as the
running package; otherwise :class:`~cogpose.errors.CheckpointError` names both versions. Writes are atomic
(temporary file + rename, :func:`cogpose.io.atomic_torch_save`).

Where checkpoints live: the package ships ``cog_default`` (:data:`DEFAULT_CHECKPOINT`) and ``cog_unsupervised`` in
``cogpose/assets``; a source checkout keeps the earlier ones (the warm starts of the training recipes) in
``checkpoints/`` at the repository root. :func:`resolve_checkpoint` finds either by name.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import torch

from cogpose import __version__
from cogpose.errors import CheckpointError, InputError
from cogpose.io import atomic_torch_save

__all__ = [
    "DEFAULT_CHECKPOINT",
    "CHECKOUT_CHECKPOINTS",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "SAMPLING_KEYS",
    "shipped_checkpoints",
    "resolve_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint_info",
    "checkpoint_sampling",
    "LoadedModel",
    "load_model",
    "widen_checkpoint",
]

_PACKAGE = Path(__file__).resolve().parents[1]
#: the checkpoint shipped inside the package (produced by the training pipeline)
DEFAULT_CHECKPOINT = _PACKAGE / "assets" / "cog_default.pt"
#: the folder of the checkpoints a source checkout keeps beside the shipped ones (absent in an installed wheel)
CHECKOUT_CHECKPOINTS = _PACKAGE.parents[1] / "checkpoints"
CHECKPOINT_FORMAT = "cogpose-checkpoint"
CHECKPOINT_FORMAT_VERSION = 1
#: the estimator's sampling options a checkpoint records (training: ``meta[key]``; inference: ``meta["inference"]``);
#: ``inplane``: the in-plane rotation search's angles (a network trained on searched queries should use it)
SAMPLING_KEYS = ("n_fine", "n_coarse", "image_size", "inplane", "novel_views")
#: the estimator options of :data:`SAMPLING_KEYS` that are not counts, with the values a checkpoint may name
CHOICE_KEYS: dict[str, tuple[Any, ...]] = {"novel_views": (True, False, "refine")}


def _named_checkpoints() -> dict[str, Path]:
    """Name -> file of every checkpoint found by name: the checkout's folder first, the shipped ones win."""
    found: dict[str, Path] = {}
    for folder in (CHECKOUT_CHECKPOINTS, DEFAULT_CHECKPOINT.parent):
        if folder.is_dir():
            found.update({p.stem: p for p in sorted(folder.glob("*.pt"))})
    return found


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints loadable by name: those shipped in ``cogpose/assets`` (``cog_default``, ...) and,
    in a source checkout, those in its ``checkpoints/`` folder (``cog_ship45``, ...)."""
    return sorted(_named_checkpoints())


def resolve_checkpoint(path: str | Path | None) -> str | Path | None:
    """A checkpoint path, or the name of a known one (``"cog_ship45"`` -> ``checkpoints/cog_ship45.pt`` in a
    checkout, ``"cog_default"`` -> ``cogpose/assets/cog_default.pt``); ``None`` / ``""`` are returned as given."""
    if path is None or str(path) == "":
        return path
    p = Path(path)
    if not p.exists() and p.suffix == "" and len(p.parts) == 1:
        named = _named_checkpoints()
        if p.name in named:
            return named[p.name]
        raise CheckpointError(f"checkpoint '{path}': no such file, and not a shipped checkpoint name "
                              f"(shipped: {', '.join(sorted(named)) or 'none'})")
    return path


def _major_minor(v: str) -> tuple[str, ...]:
    return tuple(str(v).split(".")[:2])


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    *,
    backbone: str | None = None,
    backbone_opts: Mapping[str, Any] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write an estimator checkpoint atomically (temporary file in the same folder + rename).

    Args:
        path: output file (``.pt``).
        model: a :class:`cogpose.model.COG`.
        backbone: backbone name (default: ``"none"`` for a model without features, else ``"xfeat_mnv2"``).
        backbone_opts: options for :func:`cogpose.features.build_backbone` (``device`` is dropped).
        meta: free-form metadata.

    Returns:
        the written path.
    """
    if not hasattr(model, "conf_dict") or isinstance(model, (str, Path)):
        raise InputError(f"model: save_checkpoint needs a cogpose.model.COG, got {type(model).__name__}")
    if backbone is not None and not isinstance(backbone, str):
        raise InputError(f"backbone: expected a backbone name, got {type(backbone).__name__}")
    opts = {k: v for k, v in dict(backbone_opts or {}).items() if k != "device"}
    if isinstance(opts.get("point_descriptor"), (str, Path)) and opts["point_descriptor"]:
        from cogpose.features.point_descriptor import descriptor_payload

        # the descriptor's weights go inside the checkpoint (~0.3 MB): it loads anywhere, not only beside the file
        opts["point_descriptor"] = descriptor_payload(opts["point_descriptor"])
    if isinstance(opts.get("finetuned"), (str, Path)) and opts["finetuned"]:
        # the fine-tuned late layers of the backbone (~5 MB) go inside it too, with the file they came from
        opts["finetuned"] = finetuned_payload(opts["finetuned"])
    if backbone is None:
        backbone = "none" if int(model.conf_dict.get("feat_dim", 0)) == 0 else "xfeat_mnv2"
    obj = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "cogpose_version": __version__,
        "model_conf": copy.deepcopy(model.conf_dict),
        "backbone": backbone,
        "backbone_opts": opts,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    return atomic_torch_save(obj, Path(path))


def load_checkpoint(path: str | Path) -> dict:
    """Read and validate an estimator checkpoint -> the stored dict (tensors on CPU).

    Raises:
        CheckpointError: missing / truncated / not a cogpose checkpoint / incompatible version (naming both).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint '{path}': file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types (RuntimeError, EOFError, UnpicklingError...) on bad files
        raise CheckpointError(
            f"checkpoint '{path}': cannot be read ({type(exc).__name__}: {exc}); the file is truncated or not a "
            "torch checkpoint"
        ) from exc
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        hint = ""
        if isinstance(obj, dict) and "optimizer" in obj:
            hint = " (this looks like a training checkpoint; export it with `cogpose train --export`)"
        raise CheckpointError(f"checkpoint '{path}': not a {CHECKPOINT_FORMAT} file{hint}")
    ver = str(obj.get("cogpose_version", "unknown"))
    fver = obj.get("format_version")
    if fver != CHECKPOINT_FORMAT_VERSION or _major_minor(ver) != _major_minor(__version__):
        raise CheckpointError(
            f"checkpoint '{path}': written by cogpose {ver} (format {fver}), incompatible with the installed "
            f"cogpose {__version__} (format {CHECKPOINT_FORMAT_VERSION})"
        )
    for key in ("model_conf", "model", "backbone"):
        if key not in obj:
            raise CheckpointError(f"checkpoint '{path}': missing entry '{key}'")
    return obj


def finetuned_payload(path: str | Path) -> dict:
    """A fine-tuned backbone weights file (``XFeatMNv2Backbone(finetuned=...)``) as the mapping a checkpoint
    embeds: its content and ``"source"``, the file's path."""
    from cogpose.features.xfeat_mnv2 import read_finetuned

    return {**read_finetuned(path), "source": str(path)}


def _opt_summary(key: str, value: Any) -> Any:
    """A stored backbone option as :func:`read_checkpoint_info` shows it: an embedded descriptor by its conf and
    meta, embedded fine-tuned weights by the file they came from, anything else as it is."""
    if key == "point_descriptor" and isinstance(value, dict):
        return {"conf": value.get("conf"), "meta": value.get("meta")}
    if key == "finetuned" and isinstance(value, dict):
        return {"embedded": True, "source": value.get("source")}
    return value


def read_checkpoint_info(path: str | Path) -> dict:
    """Versions, backbone, size and meta of a checkpoint (no model is built)."""
    obj = load_checkpoint(path)
    n_params = int(sum(v.numel() for v in obj["model"].values() if hasattr(v, "numel")))
    return {
        "format": obj["format"],
        "format_version": obj.get("format_version"),
        "cogpose_version": obj.get("cogpose_version"),
        "backbone": obj["backbone"],
        "backbone_opts": {k: _opt_summary(k, v) for k, v in (obj.get("backbone_opts") or {}).items()},
        "num_parameters": n_params,
        "size_bytes": Path(path).stat().st_size,
        "meta": {k: v for k, v in obj.get("meta", {}).items() if k != "train_config"},
    }


def is_choice(key: str, value: Any) -> bool:
    """Whether ``value`` is one of :data:`CHOICE_KEYS` ``[key]`` (booleans by identity: 1 is not True)."""
    return any(value is c if isinstance(c, bool) else value == c for c in CHOICE_KEYS.get(key, ()))


def checkpoint_sampling(meta: Mapping[str, Any] | None) -> dict[str, Any]:
    """The sampling an estimator uses by default for a checkpoint's ``meta``: its own inference sampling
    (``meta["inference"]``, written from the training config's ``export.inference``) where it names one, else the
    sampling it was trained with (``meta["n_fine"]`` ...); keys it names neither way are left out."""
    meta = meta or {}
    inference = meta.get("inference") if isinstance(meta.get("inference"), Mapping) else {}
    out: dict[str, Any] = {}
    for key in SAMPLING_KEYS:
        if key in CHOICE_KEYS:  # e.g. novel_views: from the inference meta only
            if key in inference and is_choice(key, inference[key]):
                out[key] = inference[key]
        elif isinstance(inference.get(key), int):
            out[key] = int(inference[key])
        elif isinstance(meta.get(key), int):
            out[key] = int(meta[key])
    return out


class LoadedModel(NamedTuple):
    """What :func:`load_model` reads from a checkpoint."""

    model: torch.nn.Module  #: the COG network with the stored weights (CPU, eval mode)
    backbone: torch.nn.Module  #: its feature backbone
    backbone_name: str
    path: str | Path  #: the checkpoint file
    sampling: dict[str, int]  #: the estimator's default sampling for it (:func:`checkpoint_sampling`)


def load_model(path: str | Path | None = None, model_overrides: Mapping[str, Any] | None = None,
               backbone_opts: Mapping[str, Any] | None = None) -> LoadedModel:
    """Build the network and backbone of a checkpoint (a path or a name, :func:`resolve_checkpoint`; default
    :data:`DEFAULT_CHECKPOINT`). ``model_overrides``: nested dicts merged into the stored model conf (entries that
    change layer shapes fail to load); ``backbone_opts``: merged into the stored backbone options."""
    from cogpose.config import deep_merge
    from cogpose.features import build_backbone
    from cogpose.model import COG

    path = resolve_checkpoint(path)
    if path is None or str(path) == "":
        if not DEFAULT_CHECKPOINT.is_file():
            raise CheckpointError(
                f"no shipped checkpoint was found at '{DEFAULT_CHECKPOINT}'; train one "
                "(`cogpose train`, see docs) and pass --checkpoint PATH, or install a release that ships it"
            )
        path = DEFAULT_CHECKPOINT
    ckpt = load_checkpoint(path)
    overrides = dict(model_overrides or {})
    conf = deep_merge(ckpt["model_conf"], overrides)
    try:
        model = COG(conf)
    except (ValueError, TypeError, KeyError) as exc:
        raise InputError(f"model overrides {overrides}: {exc}") from exc
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint '{path}': weights do not fit the model configuration ({exc})") from exc
    bopts = {**dict(ckpt.get("backbone_opts") or {}), **dict(backbone_opts or {})}
    backbone = build_backbone(ckpt["backbone"], **bopts)
    return LoadedModel(model, backbone, ckpt["backbone"], path, checkpoint_sampling(ckpt.get("meta")))


def widen_checkpoint(src: str | Path, point_descriptor: str | Path, out: str | Path) -> Path:
    """The estimator checkpoint ``src`` (a path or a shipped name) widened for the backbone ``src``'s backbone +
    ``point_descriptor``: the same network outputs (zero weights on the new columns), written to ``out``; the
    start of a training run on the point-described features (``train.init_from``)."""
    from cogpose.config import deep_merge
    from cogpose.features.described import widen_feature_input
    from cogpose.features.point_descriptor import descriptor_payload, load_descriptor
    from cogpose.model import COG

    ckpt = load_checkpoint(resolve_checkpoint(src))
    if (ckpt.get("backbone_opts") or {}).get("point_descriptor"):
        raise InputError(f"src: checkpoint '{src}' reads a point-described backbone already")
    d_old = int(ckpt["model_conf"]["feat_dim"])  # the base backbone's width: the descriptor's columns come after it
    payload = descriptor_payload(point_descriptor)  # read once: its width here, embedded by save_checkpoint
    opts = {**dict(ckpt.get("backbone_opts") or {}), "point_descriptor": payload}
    d_new = d_old + int(load_descriptor(payload).d_out)
    sem = ckpt["model_conf"].get("semantic", {})
    hidden = int(sem.get("hidden", 0) or 0) or max(int(sem.get("dim", 64)), d_old // 2)
    conf = deep_merge(ckpt["model_conf"], {"feat_dim": d_new, "semantic": {"hidden": hidden}})
    model = COG(conf)
    model.load_state_dict(widen_feature_input(ckpt["model"], d_old, d_new))
    meta = {**dict(ckpt.get("meta") or {}), "widened_from": str(src), "point_descriptor": str(point_descriptor)}
    return save_checkpoint(out, model, backbone=ckpt["backbone"], backbone_opts=opts, meta=meta)
