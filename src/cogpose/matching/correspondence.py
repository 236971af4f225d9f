r"""Soft correspondences from an affinity kernel, in every mode the paper's ablation (Tab. 4) compares.

All modes return row-stochastic ``M_pq [B, N, M]`` (query -> reference) and ``M_qp [B, M, N]`` plus the
point weights ``w_p, w_q`` used by the pose solver and the losses:

* ``argmax``: hard nearest match per row of ``log K`` (one-hot), with a straight-through softmax gradient so
  the features still learn; ``w = 1``.
* ``softmax``: row-wise softmax of ``log K`` (and column-wise for ``M_qp``); ``w = 1``.
* ``uniform_ot``: Sinkhorn with uniform marginals (``w = 1``).
* ``confidence_ot`` (COG): Sinkhorn with ``w_p = c_p / mean(c_p)``, ``w_q = c_q / mean(c_q)``.
* ``dustbin_ot``: SuperGlue-style OT with a learnable dustbin row/column (logit ``alpha``), marginals
  ``[1..1, M]`` / ``[1..1, N]``; ``M`` is the real block row-normalised, ``w`` the mass each point sends to
  real points (its matchability), normalised to mean 1.

``M_pq = Pi / (Pi 1)`` and ``M_qp = Pi^T / (Pi^T 1)`` are computed with ``log_softmax`` on the log plan.

Diagnostics (paper Tab. 5): ENT, the exponential of the mean row entropy of ``M`` (the effective number of
matched tokens), and Delta-Marginal, the mean absolute gap between the plan's marginals and the targets.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from cogpose.matching.sinkhorn import _MASKED, log_sinkhorn, normalized_marginals

__all__ = ["MODES", "Correspondence", "soft_correspondence", "ent", "delta_marginal", "soft_matches"]

MODES = ("argmax", "softmax", "uniform_ot", "confidence_ot", "dustbin_ot")


class Correspondence(NamedTuple):
    M_pq: torch.Tensor  # [B, N, M] row-stochastic
    M_qp: torch.Tensor  # [B, M, N] row-stochastic
    log_plan: torch.Tensor  # [B, N, M] (for argmax/softmax: the row-normalised log scores)
    w_p: torch.Tensor  # [B, N] target marginals / pose weights
    w_q: torch.Tensor  # [B, M]
    # log M_pq [B, N, M] / log M_qp [B, M, N] of the OT modes, kept for the losses (None for argmax / softmax):
    # the GT match loss needs exactly these, and recomputing them costs two [B, N, M] log-softmax passes + backward
    log_M_pq: torch.Tensor | None = None
    log_M_qp: torch.Tensor | None = None


def _masked(log_K, valid_p, valid_q):
    if valid_p is None and valid_q is None:
        return log_K
    B, N, M = log_K.shape
    vp = torch.ones(B, N, dtype=torch.bool, device=log_K.device) if valid_p is None else valid_p
    vq = torch.ones(B, M, dtype=torch.bool, device=log_K.device) if valid_q is None else valid_q
    return log_K.masked_fill(~(vp.unsqueeze(-1) & vq.unsqueeze(-2)), _MASKED)


def _ones(c, valid):
    w = torch.ones_like(c, dtype=torch.float32 if c.dtype not in (torch.float32, torch.float64) else c.dtype)
    return w if valid is None else w * valid.to(w.dtype)


def _balanced(w_col: torch.Tensor, w_row: torch.Tensor) -> torch.Tensor:
    """Rescale column marginals to the row total (they already agree when both clouds have n valid points)."""
    return w_col * (w_row.sum(-1, keepdim=True) / w_col.sum(-1, keepdim=True).clamp_min(1e-12))


def _straight_through_argmax(scores: torch.Tensor) -> torch.Tensor:
    soft = scores.softmax(-1)
    hard = F.one_hot(scores.argmax(-1), scores.shape[-1]).to(soft.dtype)
    return hard + soft - soft.detach()


def soft_correspondence(
    log_K: torch.Tensor,
    c_p: torch.Tensor | None = None,
    c_q: torch.Tensor | None = None,
    mode: str = "confidence_ot",
    iters: int = 2,
    dustbin_logit: torch.Tensor | None = None,
    valid_p: torch.Tensor | None = None,
    valid_q: torch.Tensor | None = None,
) -> Correspondence:
    """Correspondence matrices from ``log_K [B, N, M]`` and confidences ``c_p [B, N]``, ``c_q [B, M]``.

    See the module docstring for the modes. ``iters`` is the Sinkhorn iteration count for the OT modes;
    ``dustbin_logit`` is a scalar tensor (learnable) for ``dustbin_ot``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    log_K = log_K if log_K.dtype in (torch.float32, torch.float64) else log_K.float()
    B, N, M = log_K.shape
    ref_p = c_p if c_p is not None else log_K[..., 0]
    ref_q = c_q if c_q is not None else log_K[:, 0, :]
    if mode in ("argmax", "softmax"):
        lk = _masked(log_K, valid_p, valid_q)
        if mode == "argmax":
            M_pq = _straight_through_argmax(lk)
            M_qp = _straight_through_argmax(lk.transpose(1, 2))
        else:
            M_pq = lk.softmax(-1)
            M_qp = lk.transpose(1, 2).softmax(-1)
        return Correspondence(M_pq, M_qp, lk.log_softmax(-1), _ones(ref_p, valid_p), _ones(ref_q, valid_q))

    if mode == "uniform_ot":
        w_p, w_q = _ones(ref_p, valid_p), _ones(ref_q, valid_q)
        log_plan = log_sinkhorn(log_K, w_p, _balanced(w_q, w_p), iters, valid_p, valid_q)
    elif mode == "confidence_ot":
        if c_p is None or c_q is None:
            raise ValueError("confidence_ot needs confidences c_p and c_q")
        w_p, w_q = normalized_marginals(c_p, valid_p), normalized_marginals(c_q, valid_q)
        log_plan = log_sinkhorn(log_K, w_p, _balanced(w_q, w_p), iters, valid_p, valid_q)
    else:  # dustbin_ot
        if dustbin_logit is None:
            raise ValueError("dustbin_ot needs a dustbin_logit (learnable scalar)")
        lk = _masked(log_K, valid_p, valid_q)
        a = dustbin_logit.to(lk.dtype).reshape(1, 1, 1)
        top = torch.cat([lk, a.expand(B, N, 1)], 2)
        bottom = torch.cat([a.expand(B, 1, M), a.expand(B, 1, 1)], 2)
        aug = torch.cat([top, bottom], 1)  # [B, N+1, M+1]
        vp = _ones(ref_p, valid_p)
        vq = _ones(ref_q, valid_q)
        n_p, n_q = vp.sum(-1, keepdim=True), vq.sum(-1, keepdim=True)
        r = torch.cat([vp, n_q], -1)
        c = torch.cat([vq, n_p], -1)
        vr = None if valid_p is None else torch.cat([valid_p, valid_p.new_ones(B, 1)], -1)
        vc = None if valid_q is None else torch.cat([valid_q, valid_q.new_ones(B, 1)], -1)
        log_aug = log_sinkhorn(aug, r, c, iters, vr, vc)
        log_plan = log_aug[:, :N, :M]
        # matchability: mass sent to real points, normalised to mean 1 over valid points
        w_p = normalized_marginals(log_plan.exp().sum(-1), valid_p)
        w_q = normalized_marginals(log_plan.exp().sum(-2), valid_q)
    log_M_pq = log_plan.log_softmax(-1)
    # column-normalised along dim 1, then viewed as [B, M, N]: the same values as transpose(1, 2).log_softmax(-1)
    # without the strided softmax over a transposed view (~1.5x slower forward + backward on CPU)
    log_M_qp = log_plan.log_softmax(1).transpose(1, 2)
    return Correspondence(log_M_pq.exp(), log_M_qp.exp(), log_plan, w_p, w_q, log_M_pq, log_M_qp)


def soft_matches(M: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Convex combinations ``M X``: ``[B, N, M] x [B, M, 3] -> [B, N, 3]``."""
    return M @ X.to(M.dtype)


def ent(M: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    r"""Effective number of tokens: :math:`\exp(\frac1N\sum_i H(M_{i,:}))` for row-stochastic ``M [B, N, M]`` -> ``[B]``."""
    H = -(M * M.clamp_min(1e-30).log()).sum(-1)
    if valid is None:
        return H.mean(-1).exp()
    vf = valid.to(H.dtype)
    return ((H * vf).sum(-1) / vf.sum(-1).clamp_min(1)).exp()


def delta_marginal(
    log_plan: torch.Tensor,
    w_p: torch.Tensor,
    w_q: torch.Tensor,
    valid_p: torch.Tensor | None = None,
    valid_q: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Mean ``|Pi 1 - w_p|`` over rows and ``|Pi^T 1 - w_q|`` over columns (averaged) -> ``[B]``."""
    plan = log_plan.exp()
    dr = (plan.sum(-1) - w_p).abs()
    dc = (plan.sum(-2) - w_q).abs()
    if valid_p is not None:
        dr = (dr * valid_p).sum(-1) / valid_p.sum(-1).clamp_min(1)
    else:
        dr = dr.mean(-1)
    if valid_q is not None:
        dc = (dc * valid_q).sum(-1) / valid_q.sum(-1).clamp_min(1)
    else:
        dc = dc.mean(-1)
    return 0.5 * (dr + dc)
