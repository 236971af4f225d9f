"""SE(3)-invariant geometric inputs of the COG transformers.

* :class:`SinusoidalEmbedding` - the transformer sin/cos encoding of a scalar.
* :class:`GeometricStructureEmbedding` - GeoTransformer's pair-wise structure embedding (Qin et al., CVPR 2022,
  Sec. 3.2): for points ``p_i, p_j`` the distance ``rho_ij = ||p_i - p_j||`` and, for each of the ``k``
  nearest neighbours ``x_l`` of ``p_i``, the angle ``alpha_ijl`` between ``x_l - p_i`` and ``p_j - p_i``. Both
  are sin/cos encoded (``rho / sigma_d``, ``alpha / sigma_a``) and projected,
  ``r_ij = W_D s(rho_ij) + reduce_l W_A s(alpha_ijl)``.

  Memory: GeoTransformer materialises ``[B, N, N, k, d]`` before a max over ``k``. We use the **mean** over
  ``k`` and take it *before* the linear projection, which is exact (``mean_l W_A s_l = W_A mean_l s_l``), and
  accumulate the ``k`` sinusoid terms one at a time, so the largest tensor is ``[B, N, N, d]``. The embedding
  is computed once per forward and shared by every geometric self-attention layer
  (:class:`cogpose.model.attention.GeometricSelfAttention` folds its per-layer projection into the query so
  no per-layer ``[B, H, N, N, d]`` tensor exists either).
* :class:`LocalGeometryEncoder` - a per-point invariant descriptor (sorted k-NN distances, local covariance
  eigenvalues, distance to the centroid) -> MLP. GeoTransformer feeds KPConv features here; we have no KPConv
  backbone, so this small invariant encoder plays that role (the "projected geometric input").
* :class:`PositionEmbedding` - SAM-6D's fine-phase coordinate embedding (an MLP on xyz).

All inputs are in the model's *normalised* coordinates (see :mod:`cogpose.model.cog`), where the
reference cloud's RMS radius is ``norm_radius``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from cogpose.geometry.pointcloud import knn, pairwise_sq_dist

__all__ = [
    "SinusoidalEmbedding",
    "GeometricStructureEmbedding",
    "LocalGeometryEncoder",
    "PositionEmbedding",
    "FactoredEmbedding",
]


class FactoredEmbedding(NamedTuple):
    """The structure embedding kept in factored form ``r_ij = W_d s_d[i, j] + W_a s_a[i, j] (+ bias)``.

    ``s = [s_d | s_a]  [B, N, N, 2e]``: the parameter-free distance and angle sinusoids side by side (no
    gradient); ``W = [W_d | W_a]  [d, 2e]`` the shared projections, so ``r_ij = W s[i, j]``.
    :class:`cogpose.model.attention.GeometricSelfAttention` contracts the query with ``W_p W`` first, so ``r``
    itself is never formed and nothing of size ``[B, N, N, d]`` is kept for backward. Keeping both halves in one
    tensor makes the position term one batched product per layer (forward and backward) instead of two: the
    products are small (``[H, 2e] x [2e, N]`` per point), so their count is what costs on a CPU.
    """

    s: torch.Tensor
    W: torch.Tensor


class SinusoidalEmbedding(nn.Module):
    """``x [...] -> [..., d]``: ``[sin(x w_0), cos(x w_0), sin(x w_1), ...]`` with ``w_i = 10000^(-2i/d)``.

    Computed as one ``sin(x w + phase)`` with ``cos(a) = sin(a + pi/2)`` (no stack/concatenation pass; this
    is the hot spot of the structure embedding on CPU).
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalEmbedding: dim must be even, got {dim}")
        self.dim = dim
        freqs = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
        self.register_buffer("freqs", freqs.repeat_interleave(2), persistent=False)
        self.register_buffer("phase", torch.tensor([0.0, math.pi / 2]).repeat(dim // 2), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ang = torch.addcmul(self.phase.to(x.dtype), x.unsqueeze(-1), self.freqs.to(x.dtype))
        return ang.sin_()


def _masked_knn_self(points: torch.Tensor, k: int, valid: torch.Tensor | None) -> torch.Tensor:
    """Indices ``[B, N, k]`` of the ``k`` nearest *other* valid points of every point (itself excluded)."""
    d2 = pairwise_sq_dist(points, points)
    N = points.shape[1]
    eye = torch.eye(N, dtype=torch.bool, device=points.device)
    big = torch.finfo(d2.dtype).max / 4
    d2 = d2.masked_fill(eye, big)
    if valid is not None:
        d2 = d2.masked_fill(~valid[:, None, :], big)
    k = min(k, N - 1) if N > 1 else 1
    return d2.topk(k, dim=-1, largest=False).indices


class GeometricStructureEmbedding(nn.Module):
    """GeoTransformer's geometric structure embedding, mean-reduced over the angular neighbours.

    Args:
        dim: output width ``d`` (= the transformer width).
        emb_dim: width ``e`` of the sinusoids (default ``dim``).
        sigma_d: distance scale (normalised units); GeoTransformer / SAM-6D use 0.2 of the object radius.
        sigma_a: angle scale in degrees (GeoTransformer: 15).
        angle_k: number of neighbours for the angular term (GeoTransformer: 3).

    ``forward(points [B, N, 3], valid [B, N] | None) -> r [B, N, N, d]``, invariant to rigid motions of the
    cloud (only distances and angles enter).
    """

    def __init__(
        self, dim: int, sigma_d: float = 0.2, sigma_a: float = 15.0, angle_k: int = 3, emb_dim: int | None = None
    ):
        super().__init__()
        emb_dim = int(emb_dim or dim)
        self.sigma_d = float(sigma_d)
        self.factor_a = 180.0 / (float(sigma_a) * math.pi)
        self.angle_k = int(angle_k)
        self.embedding = SinusoidalEmbedding(emb_dim)
        self.proj_d = nn.Linear(emb_dim, dim)
        self.proj_a = nn.Linear(emb_dim, dim)

    @torch.no_grad()
    def sinusoids(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Parameter-free part ``s = [s_d | mean_l s_a]  [B, N, N, 2e]`` (no gradient needed)."""
        points = points.float()
        B, N, _ = points.shape
        ref = points.unsqueeze(1) - points.unsqueeze(2)  # [B, N(i), N(j), 3] = p_j - p_i
        dist = ref.norm(dim=-1)  # exact (no |x|^2 + |y|^2 - 2xy cancellation near the diagonal)
        s_d = self.embedding(dist / self.sigma_d)
        nn_idx = _masked_knn_self(points, self.angle_k, valid)  # [B, N, k]
        k = nn_idx.shape[-1]
        s_a = None
        for l in range(k):  # accumulate one neighbour at a time: never [B, N, N, k, d]
            anchor = torch.gather(points, 1, nn_idx[..., l, None].expand(B, N, 3)) - points  # [B, N, 3]
            a = anchor.unsqueeze(2).expand_as(ref)
            cross = torch.linalg.cross(a, ref, dim=-1).norm(dim=-1)
            dot = (a * ref).sum(-1)
            angle = torch.atan2(cross, dot)  # [B, N, N] in [0, pi]
            term = self.embedding(angle * self.factor_a)
            s_a = term if s_a is None else s_a.add_(term)  # the first term as the sum's start: one pass fewer
        s_a /= k
        # built contiguous and joined once (writing the sinusoids into strided halves is ~2x slower on CPU)
        return torch.cat([s_d, s_a], dim=-1)

    def factored(self, s: torch.Tensor) -> FactoredEmbedding:
        """Wrap precomputed sinusoids ``s [B, N, N, 2e]`` (which may be shared between modules) with this module's
        projections."""
        return FactoredEmbedding(s, torch.cat([self.proj_d.weight, self.proj_a.weight], dim=1))

    def forward(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Materialised embedding ``r [B, N, N, d]`` (for inspection and tests; the model uses :meth:`factored`)."""
        s = self.sinusoids(points, valid)
        e = self.embedding.dim
        dtype = self.proj_d.weight.dtype
        return self.proj_d(s[..., :e].to(dtype)) + self.proj_a(s[..., e:].to(dtype))


class LocalGeometryEncoder(nn.Module):
    """Per-point SE(3)-invariant descriptor -> ``[B, N, dim]``.

    Descriptor (``k + 4`` values, divided by ``scale`` where lengths): the sorted distances to the ``k``
    nearest valid neighbours, the three sorted eigenvalues (as standard deviations) of the neighbourhood
    covariance, and the distance to the valid centroid.
    """

    def __init__(self, dim: int, k: int = 16, scale: float = 1.0):
        super().__init__()
        self.k = int(k)
        self.scale = float(scale)
        self.mlp = nn.Sequential(nn.Linear(self.k + 4, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    @torch.no_grad()
    def descriptor(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        points = points.float()
        B, N, _ = points.shape
        k = min(self.k, N)
        big = torch.finfo(points.dtype).max / 4
        d2 = pairwise_sq_dist(points, points)
        if valid is not None:
            d2 = d2.masked_fill(~valid[:, None, :], big)
        idx = d2.topk(k, dim=-1, largest=False).indices  # includes the point itself
        nb = torch.gather(points.unsqueeze(1).expand(B, N, N, 3), 2, idx.unsqueeze(-1).expand(B, N, k, 3))
        # exact distances from the gathered neighbours (the |x|^2 + |y|^2 - 2xy form cancels badly near 0)
        dk = (nb - points.unsqueeze(2)).norm(dim=-1).sort(dim=-1).values / self.scale
        if k < self.k:
            dk = torch.cat([dk, dk[..., -1:].expand(B, N, self.k - k)], -1)
        nb = nb - nb.mean(2, keepdim=True)
        cov = nb.transpose(-1, -2) @ nb / k
        ev = torch.linalg.eigvalsh(cov).clamp_min(0).sqrt() / self.scale  # [B, N, 3]
        if valid is None:
            centroid = points.mean(1, keepdim=True)
        else:
            w = valid.float().unsqueeze(-1)
            centroid = (points * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1)
        dc = (points - centroid).norm(dim=-1, keepdim=True) / self.scale
        return torch.cat([dk, ev, dc], -1)

    def forward(self, points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        desc = self.descriptor(points, valid)
        return self.mlp(desc.to(self.mlp[0].weight.dtype))


class PositionEmbedding(nn.Module):
    """SAM-6D-style coordinate embedding ``xyz [B, N, 3] -> [B, N, dim]`` (MLP on ``xyz / scale``)."""

    def __init__(self, dim: int, scale: float = 1.0):
        super().__init__()
        self.scale = float(scale)
        hid = max(32, dim // 2)
        self.mlp = nn.Sequential(
            nn.Linear(3, hid), nn.ReLU(inplace=True), nn.Linear(hid, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim)
        )

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.mlp((xyz / self.scale).to(self.mlp[0].weight.dtype))
