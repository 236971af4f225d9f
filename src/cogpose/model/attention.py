"""Attention layers of the COG transformers.

* :class:`GeometricSelfAttention` - GeoTransformer's RPE self-attention:
  ``a_ij = softmax_j((q_i . k_j + q_i . W_p r_ij) / sqrt(d_h))``, values from the features only. With the
  embedding in factored form ``r_ij = W_d s_d[i,j] + W_a s_a[i,j] + b = W s[i,j] + b`` (``W = [W_d | W_a]``,
  ``s = [s_d | s_a]``) the position term is computed as ``((W_p W)^T q_i) . s[i,j]`` (the bias term
  ``q_i . W_p b`` is constant over ``j`` and cancels in the softmax), so neither ``r`` nor a per-layer ``[B, H, N, N, d_h]`` tensor is
  formed; the parameter-free sinusoids are shared by all layers.
* :class:`CrossAttention` - plain multi-head attention from one cloud to the other.
* :class:`LinearAttention` - Katharopoulos et al.'s ``elu + 1`` kernel attention, used by SAM-6D's
  sparse-to-dense fine transformer to let the dense points read from the sparse ones in ``O(N M)``.
* :class:`TransformerLayer` - attention + FFN with post-norm residuals (GeoTransformer's layer layout).

Masks: ``key_valid [B, M]`` bool masks out padded points as keys (padding repeats real points, see
:func:`cogpose.geometry.pointcloud.random_subsample`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from cogpose.model.geometric_embedding import FactoredEmbedding

__all__ = ["GeometricSelfAttention", "CrossAttention", "LinearAttention", "TransformerLayer", "FeedForward"]


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    B, N, D = x.shape
    return x.view(B, N, h, D // h).transpose(1, 2)  # [B, H, N, d_h]


def _merge(x: torch.Tensor) -> torch.Tensor:
    B, H, N, dh = x.shape
    return x.transpose(1, 2).reshape(B, N, H * dh)


def _key_mask(key_valid: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """``[B, M]`` bool -> additive ``[B, 1, 1, M]`` mask (0 / -inf-ish) or None when everything is valid."""
    if key_valid is None or bool(key_valid.all()):
        return None
    neg = torch.finfo(dtype).min / 2
    m = torch.zeros(key_valid.shape, dtype=dtype, device=key_valid.device).masked_fill(~key_valid, neg)
    return m[:, None, None, :]


class GeometricSelfAttention(nn.Module):
    """``x [B, N, d]``, factored embedding of ``r [B, N, N, d]`` -> ``[B, N, d]`` (GeoTransformer RPE attention)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.h = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        # W_p: d -> d, split by output rows per head; its bias only adds a per-row constant (softmax-invariant)
        self.p = nn.Linear(dim, dim, bias=False)

    def forward(
        self, x: torch.Tensor, r: FactoredEmbedding | torch.Tensor, key_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        B, N, D = x.shape
        q, k, v = _heads(self.q(x), self.h), _heads(self.k(x), self.h), _heads(self.v(x), self.h)
        dh = D // self.h
        Wp = self.p.weight.view(self.h, dh, D)  # [H, d_h, d]
        if isinstance(r, FactoredEmbedding):
            A = torch.einsum("hcd,de->hce", Wp, r.W).to(q.dtype)  # [H, d_h, 2e]
            q_s = torch.einsum("bhnc,hce->bhne", q, A)  # [B, H, N, 2e]
            bias = torch.einsum("bhne,bnme->bhnm", q_s, r.s.to(q.dtype))
        else:  # materialised r [B, N, N, d]
            q_r = torch.einsum("bhnc,hcd->bhnd", q, Wp.to(q.dtype))
            bias = torch.einsum("bhnd,bnmd->bhnm", q_r, r.to(q.dtype))
        bias = bias / math.sqrt(dh)
        m = _key_mask(key_valid, bias.dtype)
        if m is not None:
            bias = bias + m
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return _merge(out)


class CrossAttention(nn.Module):
    """``x [B, N, d]`` attends to ``y [B, M, d]`` -> ``[B, N, d]``."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.h = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)

    def forward(self, x: torch.Tensor, y: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        k, v = self.kv(y).chunk(2, dim=-1)
        q, k, v = _heads(self.q(x), self.h), _heads(k, self.h), _heads(v, self.h)
        m = _key_mask(key_valid, q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
        return _merge(out)


class LinearAttention(nn.Module):
    """Kernelised attention ``x [B, N, d]`` -> ``y [B, M, d]`` with ``phi = elu + 1`` (O(N M d))."""

    def __init__(self, dim: int, heads: int, eps: float = 1e-6):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.h = heads
        self.eps = eps
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)

    def forward(self, x: torch.Tensor, y: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        k, v = self.kv(y).chunk(2, dim=-1)
        q = F.elu(_heads(self.q(x), self.h)) + 1  # [B, H, N, d_h]
        k = F.elu(_heads(k, self.h)) + 1  # [B, H, M, d_h]
        v = _heads(v, self.h)
        if key_valid is not None:
            k = k * key_valid[:, None, :, None].to(k.dtype)
        kv = torch.einsum("bhmc,bhmd->bhcd", k, v)  # [B, H, d_h, d_h]
        z = 1.0 / (torch.einsum("bhnc,bhc->bhn", q, k.sum(2)) + self.eps)
        out = torch.einsum("bhnc,bhcd,bhn->bhnd", q, kv, z)
        return _merge(out)


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: int = 2, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, mult * dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(mult * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class TransformerLayer(nn.Module):
    """``x <- LN(x + Drop(W_o attn(x, ...)))``; ``x <- LN(x + FFN(x))`` (GeoTransformer's post-norm layout).

    ``kind`` is ``"geo_self"`` (:class:`GeometricSelfAttention`, call with ``r``), ``"self"`` / ``"cross"``
    (:class:`CrossAttention`; self when ``y is x``) or ``"linear"`` (:class:`LinearAttention`).
    """

    def __init__(self, dim: int, heads: int, kind: str, dropout: float = 0.0, ffn_mult: int = 2):
        super().__init__()
        self.kind = kind
        if kind == "geo_self":
            self.attn: nn.Module = GeometricSelfAttention(dim, heads)
        elif kind in ("self", "cross"):
            self.attn = CrossAttention(dim, heads)
        elif kind == "linear":
            self.attn = LinearAttention(dim, heads)
        else:
            raise ValueError(f"unknown attention kind {kind!r}")
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_mult, dropout)
        self.norm2 = nn.LayerNorm(dim)

    def forward(
        self,
        x: torch.Tensor,
        y: torch.Tensor | None = None,
        r: torch.Tensor | None = None,
        key_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if self.kind == "geo_self":
            a = self.attn(x, r, key_valid)
        else:
            a = self.attn(x, x if y is None else y, key_valid)
        x = self.norm1(x + self.drop(self.out(a)))
        return self.norm2(x + self.drop(self.ffn(x)))
