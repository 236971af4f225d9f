"""``PointDescriptor``: a learned, rotation-invariant per-point descriptor of an RGB-D view's points.

The frozen image backbones this machine can install (XFeat, MobileNetV2) describe a surface point by how it looks
from one viewpoint; two views more than ~90 deg apart see the shared surface at grazing angles and from the other
side, and their descriptors of one surface point disagree (the wide-baseline limit measured in
docs/tried/training.md, "Underfitting, not overfitting"). This module learns, on rendered views with exact correspondences, a descriptor
that aggregates a point's neighbourhood in 3D with rotation-invariant edge features, in the spirit of PPFNet /
PPF-FoldNet (Deng et al., CVPR 2018 / ECCV 2018) and DGCNN's edge convolutions (Wang et al., TOG 2019):

* every edge ``(i, j)`` to one of the ``k`` nearest neighbours is described by its point-pair feature
  ``[|d| / s, |d| / 100 mm, n_i . d^, n_j . d^, n_i . n_j]`` (``d = p_j - p_i``, ``s`` the view's extent, normals
  from the depth, oriented to the camera), which no rotation or translation of the cloud changes as long as each
  normal keeps facing the camera (the only view-dependent choice: a normal's sign);
* optionally fused with the frozen backbone's descriptor of each point (``d_in > 0``): the appearance a point
  has, carried into its neighbours' descriptors, so that a point is described by what surrounds it in 3D and
  how that looks rather than by its own pixel alone;
* ``len(conf["neighbours"])`` edge-convolution layers with growing, dilated neighbourhoods (``k`` neighbours
  taken from the ``k * dilation`` nearest) and max + mean pooling over the edges, then a linear head and an L2
  normalisation.

The output is therefore invariant to rotations of the cloud about the camera centre (tested) and, for real views,
to the camera moving around the object (the visible surface faces every camera that sees it), so two views far
apart can only differ in what each sees: its visible part of the surface and the appearance of it.

Trained with :mod:`cogpose.train.descriptor` (multi-positive InfoNCE on GT correspondences of rendered view
pairs). Shapes: ``points [B, N, 3]`` (mm, camera frame), ``valid [B, N]`` bool, ``feats [B, N, d_in]``,
output ``[B, N, d_out]`` with unit rows (``d_out + d_in`` with ``skip_in``).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from cogpose.errors import CheckpointError, InputError

__all__ = ["PointDescriptor", "default_conf", "edge_ppf", "knn_dilated", "nearest", "dilated", "pca_normals", "save_descriptor", "load_descriptor", "descriptor_payload", "descriptor_dict"]

default_conf: dict[str, Any] = {
    "d_in": 192,  # width of the backbone feature fused at the input (0: geometry only)
    "d_app": 48,  # the backbone feature is first projected to this width
    "width": 64,  # hidden width of every edge convolution
    "d_out": 64,  # descriptor width
    "neighbours": [[12, 1], [12, 2], [12, 4]],  # (k, dilation) per layer: k edges from the k * dilation nearest
    "normal_k": 12,  # neighbours of the PCA normal (cogpose.geometry.icp.estimate_normals)
    "residual_app": True,  # add the projected appearance to the output head's input (keeps what the pixel says)
    "skip_in": 0.0,  # > 0: the unit input feature is concatenated to the output with a learned weight that starts at
    # this value (cosine = (w^2 cos_in + cos_learned) / (w^2 + 1)): training starts from the backbone's own matches
}

#: fixed metric scale of the second distance channel (mm): partial views change the extent, not metric lengths
_METRIC_SCALE_MM = 100.0


def knn_dilated(points: torch.Tensor, valid: torch.Tensor, k: int, dilation: int = 1) -> torch.Tensor:
    """Indices ``[B, N, k]`` of every point's ``k`` neighbours among its ``k * dilation`` nearest valid points
    (every ``dilation``-th, the point itself included first). ``points [B, N, 3]``, ``valid [B, N]``."""
    return dilated(nearest(points, valid, k * dilation), k, dilation)


def nearest(points: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``[B, N, min(k, N)]`` of every point's nearest valid points, nearest first (itself included)."""
    d = torch.cdist(points, points)
    d = d.masked_fill(~valid[:, None, :], float("inf"))
    return d.topk(min(k, points.shape[1]), dim=-1, largest=False, sorted=True).indices


def dilated(idx: torch.Tensor, k: int, dilation: int) -> torch.Tensor:
    """Every ``dilation``-th of the sorted neighbour indices ``idx [B, N, K]``, the first ``k`` of them."""
    return idx[:, :, : k * dilation : dilation]


def pca_normals(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Unit normals ``[B, N, 3]`` from the PCA of the neighbours ``idx [B, N, k]``, oriented to the camera
    (``n . p < 0``), as :func:`cogpose.geometry.icp.estimate_normals` does."""
    nb = _gather(points, idx)
    c = nb - nb.mean(2, keepdim=True)
    _, vecs = torch.linalg.eigh((c.transpose(-1, -2) @ c).double())
    n = vecs[..., 0].to(points.dtype)
    return torch.where((n * points).sum(-1, keepdim=True) > 0, -n, n)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x [B, N, C]`` at ``idx [B, N, k]`` -> ``[B, N, k, C]``."""
    B, N, k = idx.shape
    flat = idx.reshape(B, N * k, 1).expand(-1, -1, x.shape[-1])
    return torch.gather(x, 1, flat).reshape(B, N, k, x.shape[-1])


def edge_ppf(points: torch.Tensor, normals: torch.Tensor, idx: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Point-pair features ``[B, N, k, 5]`` of the edges ``idx [B, N, k]``: ``[|d|/s, |d|/100mm, n_i.d^, n_j.d^,
    n_i.n_j]`` with ``d = p_j - p_i`` and ``scale [B]`` the view's extent ``s`` (mm). Invariant to rigid motions."""
    pj, nj = _gather(points, idx), _gather(normals, idx)
    d = pj - points[:, :, None]
    r = d.norm(dim=-1, keepdim=True)
    dh = d / r.clamp_min(1e-6)
    ni = normals[:, :, None].expand_as(nj)
    return torch.cat([r / scale[:, None, None, None], r / _METRIC_SCALE_MM, (ni * dh).sum(-1, keepdim=True),
                      (nj * dh).sum(-1, keepdim=True), (ni * nj).sum(-1, keepdim=True)], -1)  # fmt: skip


class _EdgeConv(nn.Module):
    """One edge convolution: ``h_i' = W_o [h_i, max_j e_ij, mean_j e_ij]``, ``e_ij = MLP([ppf_ij, h_j, h_i])``.

    The first linear layer of the edge MLP is split into its point parts (computed once per point, then
    gathered) and its edge part, which is the same product for a fraction of the cost.
    """

    def __init__(self, d_h: int, width: int) -> None:
        super().__init__()
        self.w_ppf = nn.Linear(5, width)
        self.w_j = nn.Linear(d_h, width, bias=False)
        self.w_i = nn.Linear(d_h, width, bias=False)
        self.edge2 = nn.Linear(width, width)
        self.out = nn.Sequential(nn.Linear(d_h + 2 * width, width), nn.LayerNorm(width), nn.ReLU())

    def forward(self, h: torch.Tensor, ppf: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        e = self.w_ppf(ppf) + _gather(self.w_j(h), idx) + self.w_i(h)[:, :, None]
        e = self.edge2(F.relu(e))
        return self.out(torch.cat([h, e.max(2).values, e.mean(2)], -1))


class PointDescriptor(nn.Module):
    """See the module docstring. ``PointDescriptor(conf)``; ``conf`` overrides :data:`default_conf`."""

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        unknown = set(conf or {}) - set(default_conf)
        if unknown:
            raise InputError(f"PointDescriptor conf: unknown keys {sorted(unknown)}")
        self.conf = {**copy.deepcopy(default_conf), **dict(conf or {})}
        c = self.conf
        self.app = nn.Linear(c["d_in"], c["d_app"]) if c["d_in"] > 0 else None
        d_h = c["d_app"] if self.app is not None else 1
        layers = []
        for _ in c["neighbours"]:
            layers.append(_EdgeConv(d_h, c["width"]))
            d_h = c["width"]
        self.layers = nn.ModuleList(layers)
        d_head = d_h + (c["d_app"] if (self.app is not None and c["residual_app"]) else 0)
        self.head = nn.Sequential(nn.Linear(d_head, c["width"]), nn.ReLU(), nn.Linear(c["width"], c["d_out"]))
        self.log_skip = None
        if c["skip_in"] > 0:
            if c["d_in"] <= 0:
                raise InputError("PointDescriptor conf: skip_in > 0 needs an input feature (d_in > 0)")
            self.log_skip = nn.Parameter(torch.tensor(math.log(float(c["skip_in"]))))

    @property
    def d_out(self) -> int:
        return int(self.conf["d_out"]) + (int(self.conf["d_in"]) if self.log_skip is not None else 0)

    def _check(self, points: torch.Tensor, valid: torch.Tensor, feats: torch.Tensor | None) -> None:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise InputError(f"points: expected [B, N, 3], got {tuple(points.shape)}")
        if valid.shape != points.shape[:2] or valid.dtype != torch.bool:
            raise InputError(f"valid: expected bool [B, N] = {tuple(points.shape[:2])}, got {valid.dtype} {tuple(valid.shape)}")
        if self.app is not None:
            if feats is None:
                raise InputError(f"feats: this descriptor fuses a {self.conf['d_in']}-d backbone feature; none given")
            if feats.shape[:2] != points.shape[:2] or feats.shape[-1] != self.conf["d_in"]:
                raise InputError(f"feats: expected [B, N, {self.conf['d_in']}], got {tuple(feats.shape)}")

    def forward(self, points: torch.Tensor, valid: torch.Tensor, feats: torch.Tensor | None = None) -> torch.Tensor:
        """``points [B, N, 3]`` (mm), ``valid [B, N]`` bool, ``feats [B, N, d_in]`` -> ``[B, N, d_out]`` (unit rows;
        rows of invalid points are computed but meaningless)."""
        self._check(points, valid, feats)
        points = points.float()
        with torch.no_grad():
            kmax = max([int(k) * int(dl) for k, dl in self.conf["neighbours"]] + [int(self.conf["normal_k"])])
            near = nearest(points, valid, kmax)  # one distance matrix and sort for every neighbourhood
            normals = pca_normals(points, near[:, :, : int(self.conf["normal_k"])])
            vm = valid[..., None].float()
            cen = (points * vm).sum(1) / vm.sum(1).clamp_min(1)
            rad = ((points - cen[:, None]).norm(dim=-1) * valid).amax(1)
            scale = (2 * rad).clamp_min(1.0)
            edges = [dilated(near, int(k), int(dl)) for k, dl in self.conf["neighbours"]]
            ppfs = [edge_ppf(points, normals, idx, scale) for idx in edges]
        if self.app is not None:
            a = self.app(F.normalize(feats.float(), dim=-1))
            h = a
        else:
            a = None
            h = points.new_ones(points.shape[0], points.shape[1], 1)
        for layer, idx, ppf in zip(self.layers, edges, ppfs):
            h = layer(h, ppf, idx)
        if a is not None and self.conf["residual_app"]:
            h = torch.cat([h, a], -1)
        out = F.normalize(self.head(h), dim=-1)
        if self.log_skip is not None:
            w = self.log_skip.exp()
            out = torch.cat([w * F.normalize(feats.float(), dim=-1), out], -1) / torch.sqrt(w * w + 1)
        return out


# ------------------------------------------------------------------------------------------- weights file

DESCRIPTOR_FORMAT = "cogpose-point-descriptor"


def save_descriptor(model: PointDescriptor, path: str | Path, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``{"format", "conf", "model", "meta"}`` atomically to ``path``."""
    import io

    from cogpose.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(descriptor_dict(model, meta), buf)
    return atomic_write_bytes(buf.getvalue(), path)


def descriptor_dict(model: PointDescriptor, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``{"format", "conf", "model", "meta"}`` dict of ``model``'s current weights (what
    :func:`save_descriptor` writes, and estimator checkpoints embed); tensors detached, on the CPU."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return {"format": DESCRIPTOR_FORMAT, "conf": copy.deepcopy(model.conf), "model": state, "meta": dict(meta or {})}


def descriptor_payload(source: str | Path | Mapping[str, Any], map_location: str | torch.device = "cpu") -> dict:
    """The ``{"format", "conf", "model", "meta"}`` dict of a descriptor: read from a file written by
    :func:`save_descriptor` (or a training state that holds one under ``"descriptor"``), or ``source`` itself when it
    is such a dict already (as estimator checkpoints embed it)."""
    if isinstance(source, Mapping):
        obj, where = dict(source), "descriptor payload"
    else:
        path = Path(source)
        if not path.is_file():
            raise CheckpointError(f"descriptor weights {path}: no such file")
        obj, where = torch.load(path, map_location=map_location, weights_only=False), f"descriptor weights {path}"
        if isinstance(obj, dict) and "descriptor" in obj:
            obj = obj["descriptor"]
    if not isinstance(obj, dict) or obj.get("format") != DESCRIPTOR_FORMAT:
        raise CheckpointError(f"{where}: not a {DESCRIPTOR_FORMAT} file")
    return obj


def load_descriptor(source: str | Path | Mapping[str, Any], map_location: str | torch.device = "cpu") -> PointDescriptor:
    """A :class:`PointDescriptor` from a file written by :func:`save_descriptor` (or a training state that holds
    one under ``"descriptor"``, or the dict of :func:`descriptor_payload`), in eval mode."""
    obj = descriptor_payload(source, map_location)
    model = PointDescriptor(obj["conf"])
    model.load_state_dict(obj["model"])
    return model.eval()
