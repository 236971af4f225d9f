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

__all__ = ["PointDescribedBackbone", "widen_feature_input"]


class PointDescribedBackbone(nn.Module):
    """``base`` image features followed by ``descriptor``'s point descriptor (see the module docstring)."""

    needs_points = True  #: forward takes ``points`` / ``valid`` (the estimator and the view cache pass them)

    def __init__(self, base: nn.Module, descriptor: nn.Module, source: str = "") -> None:
        super().__init__()
        self.base, self.descriptor = base, descriptor.eval()
        for p in self.descriptor.parameters():
            p.requires_grad_(False)
        base_parts = list(getattr(base, "parts", []) or [("base", int(base.dim))])
        self.part_scale = self.scale_for(len(base_parts))
        self.parts = base_parts + [("geom", int(descriptor.d_out))]
        self.dim = int(base.dim) + int(descriptor.d_out)
        self.source = str(source)
        self.name = f"{getattr(base, 'name', type(base).__name__)}+geom"

    @staticmethod
    def scale_for(n_base_parts: int) -> float:
        """The factor of the descriptor's unit rows beside a backbone of ``n_base_parts`` equal-norm parts."""
        return 1.0 / math.sqrt(max(1, int(n_base_parts)))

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
        with torch.no_grad():
            app = f.float() if getattr(self.descriptor, "app", None) is not None else None
            d = self.descriptor(points.float(), valid.bool(), app)
        return torch.cat([f, (d * self.part_scale).to(f.dtype)], -1)


def build_point_described(base: nn.Module, path: str | Path | Mapping[str, Any]) -> PointDescribedBackbone:
    """``base`` with the descriptor of the weights file ``path`` or of its embedded dict (estimator checkpoints
    carry it: :func:`~cogpose.features.point_descriptor.descriptor_payload`)."""
    from cogpose.features.point_descriptor import load_descriptor

    desc = load_descriptor(path)
    path = path if isinstance(path, (str, Path)) else "the embedded descriptor"
    d_in = int(desc.conf.get("d_in", 0)) if getattr(desc, "app", None) is not None else 0
    if d_in and d_in != int(base.dim):
        raise InputError(f"point_descriptor {path}: fuses a {d_in}-d feature, the backbone gives {int(base.dim)}")
    return PointDescribedBackbone(base, desc, source=str(path))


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



def widen_checkpoint(src: str | Path, point_descriptor: str | Path, out: str | Path) -> Path:
    """The estimator checkpoint ``src`` (a path or a shipped name) widened for the backbone ``src``'s backbone +
    ``point_descriptor``: the same network outputs (zero weights on the new columns), written to ``out``; the
    start of a training run on the point-described features (``train.init_from``)."""
    from cogpose.config import deep_merge
    from cogpose.features import build_backbone
    from cogpose.inference.checkpoint import load_checkpoint, resolve_checkpoint, save_checkpoint
    from cogpose.model import COG

    ckpt = load_checkpoint(resolve_checkpoint(src))
    d_old = int(ckpt["model_conf"]["feat_dim"])
    opts = {**dict(ckpt.get("backbone_opts") or {}), "point_descriptor": str(point_descriptor)}
    backbone = build_backbone(ckpt["backbone"], **opts)
    d_new = int(backbone.dim)
    sem = ckpt["model_conf"].get("semantic", {})
    hidden = int(sem.get("hidden", 0) or 0) or max(int(sem.get("dim", 64)), d_old // 2)
    conf = deep_merge(ckpt["model_conf"], {"feat_dim": d_new, "semantic": {"hidden": hidden}})
    model = COG(conf)
    model.load_state_dict(widen_feature_input(ckpt["model"], d_old, d_new))
    meta = {**dict(ckpt.get("meta") or {}), "widened_from": str(src), "point_descriptor": str(point_descriptor)}
    return save_checkpoint(out, model, backbone=ckpt["backbone"], backbone_opts=opts, meta=meta)
