"""``PointDescribedBackbone``: an image backbone's features with a learned point descriptor appended.

The feature candidate ``geom + xfeat_mnv2`` of docs/FEATURES.md as the network's input: the frozen image features
of every point (``[B, N, d_base]``) followed by a :class:`cogpose.features.point_descriptor.PointDescriptor` of the
view's points (``[B, N, d_desc]``), so that the network sees both what a point looks like and a rotation-invariant
description of the 3D neighbourhood around it.

Built by ``cogpose.features.build_backbone(name, point_descriptor=PATH)``; the backbone's own options are those of
``name``. Unlike the image-only backbones its forward needs the points::

    backbone = build_backbone("xfeat_mnv2", point_descriptor="state/descriptor/geom_all/descriptor.pt")
    feats = backbone(images, uv, points=points, valid=valid)   # [B, N, 192 + 64]

Scale: every part of ``xfeat_mnv2`` is a unit vector times ``1 / sqrt(n_parts)``; the descriptor's unit rows get
the same factor, so the appended part weighs as one more part (``backbone.parts`` ends with ``("geom", d_desc)``)
and the first ``d_base`` columns are exactly the base backbone's (a network trained on the base features and
widened with zero weights for the new columns gives the same outputs: :func:`widen_feature_input`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping
import torch
from torch import nn

from cogpose.errors import InputError

__all__ = ["PointDescribedBackbone", "append_described", "build_point_described", "describe_view_cache", "widen_feature_input"]


class PointDescribedBackbone(nn.Module):
    """``base`` image features followed by ``descriptor``'s point descriptor (see the module docstring)."""

    needs_points = True  #: forward takes ``points`` / ``valid`` (the estimator and the view cache pass them)

    def __init__(self, base: nn.Module, descriptor: nn.Module, source: str = "") -> None:
        super().__init__()
        self.base, self.descriptor = base, descriptor.eval()
        for p in self.descriptor.parameters():
            p.requires_grad_(False)
        base_parts = list(getattr(base, "parts", []) or [("base", int(base.dim))])
        self.part_scale = 1.0 / math.sqrt(len(base_parts))  # one more of the base's equal-norm parts
        self.parts = base_parts + [("geom", int(descriptor.d_out))]
        self.dim = int(base.dim) + int(descriptor.d_out)
        self.source = str(source)
        self.name = f"{getattr(base, 'name', type(base).__name__)}+geom"

    def train(self, mode: bool = True) -> "PointDescribedBackbone":  # frozen: always eval mode
        return super().train(False)

    def forward(self, images: torch.Tensor, uv: torch.Tensor, points: torch.Tensor | None = None,
                valid: torch.Tensor | None = None) -> torch.Tensor:
        """``images [B, S, S, 3]`` uint8, ``uv [B, N, 2]``, ``points [B, N, 3]`` (mm, camera frame of the same
        points), ``valid [B, N]`` bool -> ``[B, N, dim]``."""
        if points is None or valid is None:
            raise InputError(f"backbone {self.name}: needs the points and their valid mask (points=, valid=)")
        if points.shape[:2] != uv.shape[:2]:
            raise InputError(f"points: expected [B, N, 3] with [B, N] = {tuple(uv.shape[:2])}, got {tuple(points.shape)}")
        f = self.base(images, uv)
        return torch.cat([f, self.describe(points, valid, f).to(f.dtype)], -1)

    @torch.no_grad()
    def describe(self, points: torch.Tensor, valid: torch.Tensor, feats: torch.Tensor | None) -> torch.Tensor:
        """The appended columns ``[B, N, d_desc]`` for ``points [B, N, 3]`` (mm), ``valid [B, N]`` and the base
        backbone's features ``feats [B, N, d_base]`` of the same points (read by a descriptor that fuses them)."""
        return self.columns(points, valid, feats)

    def columns(self, points: torch.Tensor, valid: torch.Tensor, feats: torch.Tensor | None) -> torch.Tensor:
        """:meth:`describe` with gradients to the descriptor's weights where they require them (a descriptor
        trained with the network: ``train.tune_descriptor``)."""
        app = feats.float() if self.fuses else None
        return self.descriptor(points.float(), valid.bool(), app) * self.part_scale

    @property
    def fuses(self) -> bool:
        """Whether the descriptor reads the base backbone's features of its points (``d_in > 0``)."""
        return getattr(self.descriptor, "app", None) is not None


def append_described(batch: dict[str, Any], backbone: PointDescribedBackbone, sides: tuple[str, ...] = ("q", "r")) -> dict[str, Any]:
    """Complete a training batch read from a view cache of the *base* backbone: ``{s}_feats [B, N, d_base]`` gets
    the descriptor's columns appended (``[B, N, d_base + d_desc]``), computed from each view's stored points
    ``{s}_stored_points [B, S, 3]`` / ``{s}_stored_valid [B, S]`` and taken at the sample's subset ``{s}_sel [B, N]``
    (the view cache's ``stored_points``), so that a view is described from the same points whichever subset a
    step draws, as the estimator describes its 1024. Gradients reach the descriptor when it requires them.

    Sides whose features already have the full width (a described cache) are left as they are.
    """
    d_base = int(backbone.base.dim)
    for s in sides:
        feats = batch[f"{s}_feats"]
        if feats.shape[-1] == backbone.dim:
            continue
        if feats.shape[-1] != d_base:
            raise InputError(f"{s}_feats: {feats.shape[-1]}-d, backbone {backbone.name} gives {d_base} (base) "
                             f"or {backbone.dim} (described) columns")  # fmt: skip
        if f"{s}_stored_points" not in batch:
            raise InputError(f"{s}_feats: the base backbone's {d_base} columns without the view's stored points to "
                             f"describe (set data.cache.stored_points: true, or read a described cache)")  # fmt: skip
        if backbone.fuses:
            raise InputError(f"backbone {backbone.name}: its descriptor fuses the base features, which a view cache "
                             "keeps only at the drawn subset; describe the cache instead (`cogpose cache-views "
                             "--point-descriptor`)")  # fmt: skip
        cols = backbone.columns(batch[f"{s}_stored_points"], batch[f"{s}_stored_valid"].bool(), None)
        sel = batch[f"{s}_sel"].long()
        cols = torch.gather(cols, 1, sel[..., None].expand(-1, -1, cols.shape[-1]))
        batch[f"{s}_feats"] = torch.cat([feats.float(), cols.to(torch.float32)], -1)
    return batch


def build_point_described(base: nn.Module, path: str | Path | Mapping[str, Any]) -> PointDescribedBackbone:
    """``base`` with the descriptor of the weights file ``path`` or of its embedded dict (estimator checkpoints
    carry it: :func:`~cogpose.features.point_descriptor.descriptor_payload`)."""
    from cogpose.features.point_descriptor import load_descriptor

    desc = load_descriptor(path)
    path = path if isinstance(path, (str, Path)) else "the embedded descriptor"
    wrapped = PointDescribedBackbone(base, desc, source=str(path))
    d_in = int(desc.conf.get("d_in", 0))
    if wrapped.fuses and d_in != int(base.dim):
        raise InputError(f"point_descriptor {path}: fuses a {d_in}-d feature, the backbone gives {int(base.dim)}")
    return wrapped


def widen_feature_input(state: dict[str, torch.Tensor], d_old: int, d_new: int) -> dict[str, torch.Tensor]:
    """A COG state dict trained on ``d_old``-d features, widened to ``d_new``: every weight that reads the
    features (``coarse.feat_in``, ``fine.feat_in``, the semantic head's first layers) gets zero columns for the new
    inputs, so the widened network computes exactly what the old one did until training moves them.

    Keep ``model.semantic.hidden`` at the old width (``max(dim, d_old // 2)``) when building the widened model.
    """
    if d_new < d_old:
        raise InputError(f"widen_feature_input: d_new={d_new} < d_old={d_old}")
    out = dict(state)
    for key, w in state.items():
        if key.endswith(".weight") and w.dim() == 2 and w.shape[1] == d_old and (
            key.endswith("feat_in.weight") or key.startswith("semantic_head.")
        ):
            out[key] = torch.cat([w, w.new_zeros(w.shape[0], d_new - d_old)], 1)
    return out


def describe_view_cache(
    cache: str | Path, descriptor: str | Path, base: nn.Module, out: str | Path | None = None, batch_size: int = 16,
    progress: bool = True,
) -> Path:
    """A copy of the view cache ``cache`` whose features have the learned point descriptor of the weights file
    ``descriptor`` appended, as :class:`cogpose.features.described.PointDescribedBackbone` computes it at
    inference (same points, same scale): the training cache of a network whose backbone is
    ``build_backbone(name, point_descriptor=descriptor)``; ``base``: the backbone the cache was built with (its
    ``parts`` set the scale).

    Returns the new folder (default ``cache`` + ``+geom``, beside it). Shard files already written are skipped
    (resumable); each is written atomically.
    """
    import io
    import json

    from cogpose.data.view_cache import _cache_meta, _missing_targets
    from cogpose.io import atomic_write_bytes

    src = Path(cache)
    mp = src / "cache_meta.json"
    if not mp.is_file():
        raise InputError(f"view cache {src}: no cache_meta.json (build it with `cogpose cache-views`)")
    meta = json.loads(mp.read_text())
    files = sorted(src.glob("shard-*.pt"))
    if not files:
        raise InputError(f"view cache {src}: no shard-*.pt files")
    described = build_point_described(base, descriptor)  # the columns the estimator's backbone appends
    d_base = int(base.dim)
    out = Path(out) if out is not None else src.parent / f"{src.name}+geom"
    _cache_meta(out, {**meta, "backbone": f"{meta['backbone']}+geom", "point_descriptor": str(descriptor),
                      "d_base": d_base})  # fmt: skip
    for f, target in _missing_targets([(f, out / f.name) for f in files], f"describe {src.parent.name}", "file", progress):
        obj = torch.load(f, map_location="cpu", weights_only=False)
        if len(obj["name"]) and obj["feats"].shape[-1] != d_base:
            raise InputError(f"base: a {d_base}-d backbone, the cache file {f} holds {obj['feats'].shape[-1]}-d features")
        parts = [described.describe(obj["points"][i : i + batch_size], obj["valid"][i : i + batch_size],
                                    obj["feats"][i : i + batch_size]).to(torch.float16)
                 for i in range(0, len(obj["name"]), batch_size)]  # fmt: skip
        d = torch.cat(parts) if parts else torch.zeros(0, obj["feats"].shape[1], described.dim - d_base,
                                                       dtype=torch.float16)  # fmt: skip
        obj["feats"] = torch.cat([obj["feats"], d], -1)
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(buf.getvalue(), target)
    return out
