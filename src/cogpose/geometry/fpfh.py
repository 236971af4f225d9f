"""Fast Point Feature Histograms (FPFH, Rusu et al., ICRA 2009) in plain torch, batched, CPU or GPU.

Used by the estimator as a second, purely geometric source of pose hypotheses (``post.geo_hypotheses``): at
wide baselines the learned plan and FPFH fail on different pairs (on the yardstick's 90-180 deg bins each solves
pairs the other does not), and the verification score chooses among both. The Open3D baseline
(:mod:`cogpose.baselines.registration`) computes the same descriptor with Open3D; this one needs only torch, so
the core stays importable with torch + numpy.

For a point ``p_s`` with normal ``n_s`` and a neighbour ``p_t`` (normal ``n_t``), ``d = p_t - p_s``, the pair
is ordered so that the source normal makes the smaller angle with the line (as in the paper), and with the
Darboux frame ``u = n_s``, ``v = u x d / |u x d|``, ``w = u x v``:

.. math::

    \\alpha = v \\cdot n_t, \\quad \\phi = u \\cdot d / |d|, \\quad
    \\theta = \\operatorname{atan2}(w \\cdot n_t, u \\cdot n_t)

Each of the three is binned into 11 bins over its range (``[-1, 1]``, ``[-1, 1]``, ``[-pi, pi]``); the
simplified histogram SPFH(s) is the share of neighbours in each bin (x 100), and

.. math::

    \\mathrm{FPFH}(s) = \\mathrm{SPFH}(s) + \\frac{1}{k} \\sum_{t} \\frac{1}{|p_t - p_s|} \\mathrm{SPFH}(t)

with the neighbour sum re-normalised to 100 per sub-histogram (as Open3D does), giving ``[.., 33]`` features.
"""

from __future__ import annotations

import math

import torch

__all__ = ["fpfh", "mutual_matches"]

_BINS = 11


def _pair_features(p: torch.Tensor, n: torch.Tensor, pn: torch.Tensor, nn: torch.Tensor) -> torch.Tensor:
    """Bin indices ``[B, N, k, 3]`` of the (alpha, phi, theta) triple of each point and neighbour.

    ``p, n [B, N, 1, 3]`` the points and normals, ``pn, nn [B, N, k, 3]`` their neighbours'."""
    d = pn - p
    dist = d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    d = d / dist
    a_s = (n * d).sum(-1)
    a_t = (nn * d).sum(-1)
    swap = a_s.abs() < a_t.abs()  # the source normal must make the smaller angle with the line (larger |cos|)
    u = torch.where(swap[..., None], nn, n.expand_as(nn))
    nt = torch.where(swap[..., None], n.expand_as(nn), nn)
    dd = torch.where(swap[..., None], -d, d)
    phi = (u * dd).sum(-1)
    v = torch.linalg.cross(dd, u, dim=-1)
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    w = torch.linalg.cross(u, v, dim=-1)
    alpha = (v * nt).sum(-1)
    theta = torch.atan2((w * nt).sum(-1), (u * nt).sum(-1))
    h_a = ((alpha + 1) * 0.5 * _BINS).floor()
    h_p = ((phi + 1) * 0.5 * _BINS).floor()
    h_t = ((theta + math.pi) / (2 * math.pi) * _BINS).floor()
    return torch.stack([h_a, h_p, h_t], -1).clamp(0, _BINS - 1).long()


def fpfh(
    points: torch.Tensor,
    normals: torch.Tensor,
    radius: torch.Tensor | float,
    valid: torch.Tensor | None = None,
    max_nn: int = 32,
) -> torch.Tensor:
    """FPFH descriptors of ``points [B, N, 3]`` with unit ``normals [B, N, 3]``.

    Args:
        radius: neighbourhood radius, a float or ``[B]`` (same unit as the points; Open3D's recipe uses 5 voxels).
        valid: ``[B, N]`` bool; invalid points neither get nor give features (their rows are zero).
        max_nn: at most this many neighbours (the nearest) inside ``radius``.

    Returns:
        ``[B, N, 33]`` float features (three 11-bin sub-histograms, each summing to 200 for a point with
        neighbours: 100 from its own SPFH, 100 from its neighbours'; zero rows where a point has no neighbour).
    """
    if points.ndim != 3 or points.shape[-1] != 3 or normals.shape != points.shape:
        raise ValueError(f"fpfh: points and normals must both be [B, N, 3], got {tuple(points.shape)} and "
                         f"{tuple(normals.shape)}")
    B, N, _ = points.shape
    dev = points.device
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=dev)
    r = torch.as_tensor(radius, dtype=points.dtype, device=dev).reshape(-1)
    r = r.expand(B) if r.numel() == 1 else r
    k = min(max_nn + 1, N)
    d = torch.cdist(points, points).masked_fill(~(valid[:, :, None] & valid[:, None, :]), float("inf"))
    dk, idx = d.topk(k, dim=-1, largest=False)  # [B, N, k], the point itself first
    dk, idx = dk[..., 1:], idx[..., 1:]
    nb_ok = (dk <= r[:, None, None]) & (dk > 0) & valid[..., None]  # [B, N, k-1]
    bi = torch.arange(B, device=dev)[:, None, None]
    h = _pair_features(points[:, :, None], normals[:, :, None], points[bi, idx], normals[bi, idx])
    onehot = torch.zeros(B, N, k - 1, 3, _BINS, dtype=points.dtype, device=dev)
    onehot.scatter_(-1, h[..., None], 1.0)
    onehot = onehot * nb_ok[..., None, None]
    cnt = nb_ok.sum(-1).clamp_min(1).to(points.dtype)  # [B, N]
    spfh = onehot.sum(2) * (100.0 / cnt)[..., None, None]  # [B, N, 3, 11]
    wgt = nb_ok.to(points.dtype) / dk.clamp_min(1e-9)  # 1 / distance to each neighbour
    nsum = (wgt[..., None, None] * spfh[bi, idx]).sum(2)  # [B, N, 3, 11]
    tot = nsum.sum(-1, keepdim=True)
    nsum = torch.where(tot > 0, nsum * 100.0 / tot.clamp_min(1e-12), nsum)
    out = (spfh + nsum).reshape(B, N, 3 * _BINS)
    has = nb_ok.any(-1) & valid
    return out * has[..., None]


def mutual_matches(F_p: torch.Tensor, F_q: torch.Tensor, valid_p: torch.Tensor, valid_q: torch.Tensor):
    """Nearest neighbours of ``F_p [B, N, C]`` in ``F_q [B, M, C]`` (L2) and whether each is mutual.

    Returns ``idx [B, N]`` (index into the second set) and ``mutual [B, N]`` (bool, False for invalid rows)."""
    d = torch.cdist(F_p, F_q).masked_fill(~valid_q[:, None, :], float("inf"))
    d = d.masked_fill(~valid_p[:, :, None], float("inf"))
    idx = d.argmin(-1)  # [B, N]
    back = d.argmin(-2)  # [B, M]
    mutual = back.gather(1, idx) == torch.arange(F_p.shape[1], device=F_p.device)[None]
    return idx, mutual & valid_p & valid_q.gather(1, idx)
