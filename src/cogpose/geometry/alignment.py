r"""Weighted rigid alignment (Umeyama / Kabsch), batched and differentiable.

Given corresponding points ``X, Y [B, N, 3]`` and weights ``w [B, N] >= 0`` we solve

.. math::

    R^*, t^* = \arg\min_{R \in SO(3),\, t} \sum_i w_i \, \| R x_i + t - y_i \|^2

in closed form: with weighted centroids :math:`\bar x, \bar y` and cross-covariance
:math:`A = \sum_i w_i (y_i - \bar y)(x_i - \bar x)^\top = U S V^\top`,
:math:`R = U \,\mathrm{diag}(1, 1, d)\, V^\top` with :math:`d = \mathrm{sign}\det(U V^\top)` (reflection fix)
and :math:`t = \bar y - R \bar x`.

**Gradients.** Autograd through ``torch.linalg.svd`` is unstable when singular values coincide (the usual
``1 / (s_i^2 - s_j^2)`` terms). The rotation is the (special) orthogonal polar factor of ``A``, whose derivative
only involves ``1 / (s'_i + s'_j)`` with ``s' = (s_1, s_2, d s_3)``: it is well defined for equal singular values
and only blows up when two of them are ~0 (or ``s_1 = s_3`` with a reflection). :class:`_SpecialPolar`
implements that derivative with the denominators clamped at ``eps`` in magnitude, so gradients stay finite for
every input, including degenerate ones.

**Degenerate inputs** (documented fallbacks, never NaN): all weights zero -> uniform weights; one point, all
points equal -> ``A = 0`` -> ``R = I`` and ``t = \bar y - \bar x``; collinear points -> a valid rotation that
aligns the line (the rotation about it is arbitrary but finite).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["Alignment", "weighted_umeyama", "joint_umeyama", "robust_plan_umeyama", "rotation_from_covariance"]


class Alignment(NamedTuple):
    """``R [B, 3, 3]`` and ``t [B, 3]`` such that ``Y ~= R X + t``."""

    R: torch.Tensor
    t: torch.Tensor


class _SpecialPolar(torch.autograd.Function):
    """``A [B, 3, 3] -> R = U diag(1, 1, d) V^T`` with a stable, finite backward pass."""

    @staticmethod
    def forward(ctx, A: torch.Tensor, eps: float):  # type: ignore[override]
        U, S, Vh = torch.linalg.svd(A)
        V = Vh.transpose(-1, -2)
        d = torch.det(U @ Vh)
        d = torch.where(d < 0, -torch.ones_like(d), torch.ones_like(d))
        Dvec = torch.ones_like(S)
        Dvec[..., 2] = d
        Up = U * Dvec.unsqueeze(-2)  # U' = U D
        R = Up @ Vh
        Sp = S * Dvec  # s' = D s
        ctx.save_for_backward(Up, V, Sp)
        ctx.eps = eps
        return R

    @staticmethod
    def backward(ctx, G: torch.Tensor):  # type: ignore[override]
        Up, V, Sp = ctx.saved_tensors
        Gt = Up.transpose(-1, -2) @ G @ V
        denom = Sp.unsqueeze(-1) + Sp.unsqueeze(-2)
        sign = torch.where(denom < 0, -torch.ones_like(denom), torch.ones_like(denom))
        denom = sign * denom.abs().clamp_min(ctx.eps)
        Z = (Gt - Gt.transpose(-1, -2)) / denom
        Z = Z - torch.diag_embed(torch.diagonal(Z, dim1=-2, dim2=-1))
        return Up @ Z @ V.transpose(-1, -2), None


def rotation_from_covariance(A: torch.Tensor, eps: float | None = None) -> torch.Tensor:
    """Rotation maximising ``tr(R^T A)`` for ``A [B, 3, 3]`` (reflection-safe, stable gradient)."""
    if eps is None:
        eps = 1e-12 if A.dtype == torch.float64 else 1e-6
    return _SpecialPolar.apply(A, eps)


def weighted_umeyama(
    X: torch.Tensor,
    Y: torch.Tensor,
    weights: torch.Tensor | None = None,
    eps: float = 1e-8,
) -> Alignment:
    """Weighted rigid alignment ``Y ~= R X + t`` (no scale).

    Args:
        X: source points ``[B, N, 3]`` (or ``[N, 3]``).
        Y: target points ``[B, N, 3]``, ``Y[:, i]`` corresponds to ``X[:, i]``.
        weights: ``[B, N]`` non-negative weights (``None`` = uniform). Rows whose weights sum to
            ``<= eps`` fall back to uniform weights.

    Returns:
        :class:`Alignment` with ``R [B, 3, 3]``, ``t [B, 3]`` (unbatched if the input was).
    """
    squeeze = X.ndim == 2
    if squeeze:
        X, Y = X[None], Y[None]
        weights = None if weights is None else weights[None]
    if X.shape != Y.shape or X.shape[-1] != 3:
        raise ValueError(f"X and Y must both be [B, N, 3], got {tuple(X.shape)} and {tuple(Y.shape)}")
    if X.shape[1] == 0:
        raise ValueError("weighted_umeyama: need at least one correspondence")
    B, N, _ = X.shape
    if weights is None:
        w = torch.ones(B, N, dtype=X.dtype, device=X.device)
    else:
        if weights.shape != (B, N):
            raise ValueError(f"weights must be [B, N] = {(B, N)}, got {tuple(weights.shape)}")
        w = weights.to(X.dtype).clamp_min(0)
    wsum = w.sum(-1, keepdim=True)
    uniform = torch.full_like(w, 1.0 / N)
    w = torch.where(wsum > eps, w / wsum.clamp_min(eps), uniform)
    mx = (w.unsqueeze(-1) * X).sum(1)
    my = (w.unsqueeze(-1) * Y).sum(1)
    Xc = X - mx.unsqueeze(1)
    Yc = Y - my.unsqueeze(1)
    A = (Yc * w.unsqueeze(-1)).transpose(1, 2) @ Xc  # [B, 3, 3] = sum w y x^T
    R = rotation_from_covariance(A)
    t = my - (R @ mx.unsqueeze(-1)).squeeze(-1)
    if squeeze:
        return Alignment(R[0], t[0])
    return Alignment(R, t)


def joint_umeyama(
    P: torch.Tensor,
    Q: torch.Tensor,
    M_pq: torch.Tensor,
    M_qp: torch.Tensor,
    w_p: torch.Tensor,
    w_q: torch.Tensor,
) -> Alignment:
    r"""The paper's two-direction solve (Eq. 5): :math:`\mathcal U([P | M_{qp} P], [M_{pq} Q | Q], [w_p | w_q])`.

    Args:
        P: query points ``[B, N, 3]``; Q: reference points ``[B, M, 3]``.
        M_pq: row-stochastic ``[B, N, M]`` (query -> reference soft matches ``M_pq Q``).
        M_qp: row-stochastic ``[B, M, N]`` (reference -> query soft matches ``M_qp P``).
        w_p, w_q: normalised confidences ``[B, N]``, ``[B, M]``.

    Returns:
        :class:`Alignment` mapping query onto reference in column form, ``q ~= R p + t``; in the paper's
        row-vector notation ``R_pq = R^T``, ``t_pq = t`` (see :func:`cogpose.geometry.transforms.paper_to_column`).
        The inverse (reference -> query) is ``(R^T, -R^T t)``.
    """
    X = torch.cat([P, M_qp @ P], dim=1)
    Y = torch.cat([M_pq @ Q, Q], dim=1)
    w = torch.cat([w_p, w_q], dim=1)
    return weighted_umeyama(X, Y, w)


def robust_plan_umeyama(P: torch.Tensor, Q: torch.Tensor, M_pq: torch.Tensor, M_qp: torch.Tensor, w_p: torch.Tensor,
                        w_q: torch.Tensor, sigma: float, iters: int = 5) -> Alignment:
    r"""A robust form of :func:`joint_umeyama`: each point's most likely partner in the plan instead of the soft
    mean, and iteratively reweighted least squares on the residuals.

    The two directions' hard matches (``argmax`` of each row of ``M_pq`` and ``M_qp``) are weighted by the
    confidences times the row's largest entry, solved once, then ``iters`` times re-solved with each weight
    multiplied by the Geman-McClure factor :math:`(\sigma^2 / (\sigma^2 + r^2))^2` of its residual ``r`` under
    the current pose. The soft mean of a diffuse row lies inside the other cloud, not on its surface, so its
    residual says little about the match; a hard match is right or wrong, and the reweighting lets the wrong
    ones go. (GeoTransformer's local-to-global registration refines its pose the same way, by repeated weighted
    solves over the matches the current pose keeps; the paper is silent on robust solving.) A batch row whose
    weights all vanish keeps its previous pose. Not differentiable through the matches (``argmax``): for
    inference.

    Args:
        P: query points ``[B, N, 3]``; Q: reference points ``[B, M, 3]``.
        M_pq: row-stochastic ``[B, N, M]``; M_qp: row-stochastic ``[B, M, N]`` (as :func:`joint_umeyama`).
        w_p, w_q: non-negative weights ``[B, N]``, ``[B, M]`` (the normalised confidences; 0 on padding).
        sigma: the residual scale, in the points' units.
        iters: reweighting rounds (0: the hard matches' weighted solve alone).

    Returns:
        :class:`Alignment` ``q ~= R p + t`` (query onto reference), as :func:`joint_umeyama`.
    """
    B, N, M = M_pq.shape
    if P.shape != (B, N, 3) or Q.shape != (B, M, 3) or M_qp.shape != (B, M, N):
        raise ValueError(f"robust_plan_umeyama: P {tuple(P.shape)}, Q {tuple(Q.shape)}, M_pq {tuple(M_pq.shape)}, "
                         f"M_qp {tuple(M_qp.shape)} do not agree")  # fmt: skip
    if w_p.shape != (B, N) or w_q.shape != (B, M):
        raise ValueError(f"robust_plan_umeyama: w_p {tuple(w_p.shape)}, w_q {tuple(w_q.shape)}; expected {(B, N)}, {(B, M)}")
    if not sigma > 0 or iters < 0:
        raise ValueError(f"robust_plan_umeyama: sigma must be > 0 and iters >= 0, got {sigma}, {iters}")
    top_pq, j_pq = M_pq.max(-1)
    top_qp, j_qp = M_qp.max(-1)
    X = torch.cat([P, torch.gather(P, 1, j_qp.unsqueeze(-1).expand(-1, -1, 3))], 1)
    Y = torch.cat([torch.gather(Q, 1, j_pq.unsqueeze(-1).expand(-1, -1, 3)), Q], 1)
    w = torch.cat([w_p * top_pq, w_q * top_qp], 1).clamp_min(0)
    ali = weighted_umeyama(X, Y, w)
    R, t = ali.R, ali.t
    for _ in range(int(iters)):
        r2 = (X @ R.transpose(-1, -2) + t.unsqueeze(1) - Y).pow(2).sum(-1)
        wk = w * (sigma**2 / (sigma**2 + r2)) ** 2
        ok = wk.sum(-1) > 1e-6 * w.sum(-1).clamp_min(1e-30)
        step = weighted_umeyama(X, Y, wk)
        R = torch.where(ok[:, None, None], step.R, R)
        t = torch.where(ok[:, None], step.t, t)
    return Alignment(R, t)
