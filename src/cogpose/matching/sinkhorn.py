r"""Log-domain Sinkhorn with arbitrary target marginals and the COG affinity kernel.

Paper, supplementary Alg. 1: with ``log K [B, N, M]`` and marginals ``w_row [B, N]``, ``w_col [B, M]``,
starting from ``u = v = 0``, repeat ``T`` times

.. math::

    u_i \leftarrow \log w^{row}_i - \log\sum_j \exp(\log K_{ij} + v_j), \qquad
    v_j \leftarrow \log w^{col}_j - \log\sum_i \exp(\log K_{ij} + u_i),

and return :math:`\log \Pi_{ij} = \log K_{ij} + u_i + v_j`. After the last ``v`` update the column sums of
:math:`\Pi` equal ``w_col`` exactly and the row sums approach ``w_row`` as ``T`` grows.

Padded points (``valid = False``) get zero mass: their kernel entries are set to a large negative finite
value (not ``-inf``, which would create ``inf - inf = NaN``) and their marginals to a tiny positive value.
All computations run in float32 or float64 even under autocast.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["log_sinkhorn", "affinity_log_kernel", "normalized_marginals"]

_MASKED = -1e6  # finite "minus infinity" for masked log-kernel entries
_TINY = 1e-12


def _float(x: torch.Tensor) -> torch.Tensor:
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def log_sinkhorn(
    log_K: torch.Tensor,
    w_row: torch.Tensor,
    w_col: torch.Tensor,
    iters: int = 2,
    valid_row: torch.Tensor | None = None,
    valid_col: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log-domain Sinkhorn (paper Alg. 1).

    Args:
        log_K: log affinity ``[B, N, M]``.
        w_row: target row marginals ``[B, N]`` (>= 0), e.g. ``w_p = c_p / mean(c_p)``.
        w_col: target column marginals ``[B, M]``. ``sum(w_row)`` should equal ``sum(w_col)``
            (both are ``n`` for normalised confidences); otherwise the last (column) update wins.
        iters: number of ``(u, v)`` updates ``T`` (paper default 2). ``0`` returns ``log_K`` unchanged.
        valid_row, valid_col: optional ``[B, N]`` / ``[B, M]`` bool masks of real (non-padded) points.

    Returns:
        ``log_plan [B, N, M]``; ``plan = log_plan.exp()``.
    """
    if log_K.ndim != 3:
        raise ValueError(f"log_K must be [B, N, M], got {tuple(log_K.shape)}")
    B, N, M = log_K.shape
    if w_row.shape != (B, N) or w_col.shape != (B, M):
        raise ValueError(
            f"marginals must be [B, N]={(B, N)} and [B, M]={(B, M)}, got {tuple(w_row.shape)}, {tuple(w_col.shape)}"
        )
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    log_K = _float(log_K)
    dtype = log_K.dtype
    w_row, w_col = w_row.to(dtype), w_col.to(dtype)
    all_valid = (valid_row is None or bool(valid_row.all())) and (valid_col is None or bool(valid_col.all()))
    if not all_valid:  # (no [B, N, M] masking pass when nothing is padded, the usual case in training)
        vr = torch.ones(B, N, dtype=torch.bool, device=log_K.device) if valid_row is None else valid_row
        vc = torch.ones(B, M, dtype=torch.bool, device=log_K.device) if valid_col is None else valid_col
        mask = vr.unsqueeze(-1) & vc.unsqueeze(-2)
        log_K = log_K.masked_fill(~mask, _MASKED)
        w_row = torch.where(vr, w_row, torch.zeros_like(w_row))
        w_col = torch.where(vc, w_col, torch.zeros_like(w_col))
    log_wr = w_row.clamp_min(_TINY).log()
    log_wc = w_col.clamp_min(_TINY).log()
    u = torch.zeros(B, N, dtype=dtype, device=log_K.device)
    v = torch.zeros(B, M, dtype=dtype, device=log_K.device)
    for it in range(iters):
        # v = 0 before the first update: log_K itself, without a [B, N, M] addition
        u = log_wr - torch.logsumexp(log_K if it == 0 else log_K + v.unsqueeze(1), dim=2)
        v = log_wc - torch.logsumexp(log_K + u.unsqueeze(2), dim=1)
    return log_K + u.unsqueeze(2) + v.unsqueeze(1)


def affinity_log_kernel(
    G_p: torch.Tensor,
    G_q: torch.Tensor,
    S_p: torch.Tensor | None = None,
    S_q: torch.Tensor | None = None,
    tau: float = 0.01,
    lam: float = 3.0,
    eps: float = 1e-6,
) -> torch.Tensor:
    r"""Log of the COG affinity kernel, paper Eq. (2) / supplementary Eq. (kernel):

    .. math::

        \log K_{ij} = \tfrac{1}{\tau} \langle G_{p,i}, G_{q,j} \rangle_{\cos}
            + \tfrac{\lambda}{\tau} \log\big(1 + \langle S_{p,i}, S_{q,j} \rangle_{\cos} + \epsilon\big)

    computed in log space (never forming ``K``, whose entries overflow for ``tau = 0.01``).

    Args:
        G_p, G_q: geometric features ``[B, N, d_g]``, ``[B, M, d_g]``.
        S_p, S_q: semantic features ``[B, N, d_s]``, ``[B, M, d_s]`` or ``None`` (no semantic prior).
        tau: temperature (paper 0.01). lam: semantic prior weight (paper 3; ``0`` disables it).
        eps: stabiliser inside the log (paper 1e-6).

    Returns:
        ``log_K [B, N, M]``.
    """
    G_p, G_q = _float(G_p), _float(G_q)
    log_K = (F.normalize(G_p, dim=-1) @ F.normalize(G_q, dim=-1).transpose(-1, -2)) / tau
    if S_p is not None and S_q is not None and lam != 0 and S_p.shape[-1] > 0:
        S_p, S_q = _float(S_p), _float(S_q)
        cos_s = F.normalize(S_p, dim=-1) @ F.normalize(S_q, dim=-1).transpose(-1, -2)
        log_K = log_K + (lam / tau) * torch.log((1.0 + cos_s).clamp_min(0) + eps)
    return log_K


def normalized_marginals(c: torch.Tensor, valid: torch.Tensor | None = None, eps: float = 1e-8) -> torch.Tensor:
    r"""Normalised confidences :math:`w = c / \bar c` (mean over valid points), so ``sum(w) = n_valid``.

    ``c [B, N]`` in [0, 1] -> ``w [B, N]``; padded points (``valid = False``) get 0. The normalisation makes
    the weighting scale-free: if all confidences are tiny, ``w`` is still ~uniform (paper supp., Stability).
    """
    c = _float(c)
    if valid is None:
        mean = c.mean(-1, keepdim=True)
        return c / mean.clamp_min(eps)
    vf = valid.to(c.dtype)
    mean = (c * vf).sum(-1, keepdim=True) / vf.sum(-1, keepdim=True).clamp_min(1)
    return c * vf / mean.clamp_min(eps)
