"""Pose hypotheses from COG's correspondences and their verification without a CAD model.

The paper's inference solves one confidence-weighted Umeyama problem over the whole soft plan. At wide
baselines most of the plan's matches are wrong (10-20 % inliers), and one weighted solve lets them outvote the
right ones. As SAM-6D's hypothesis stage and RANSAC pipelines do, we instead

1. **sample** many minimal sets of 3 matches (:func:`sample_hypotheses`) and re-fit each on its consensus set
   (:func:`refine_hypotheses`, the local optimisation of LO-RANSAC: a pose from 3 noisy matches is off by tens of
   degrees even when all three are right; the re-fit on every match it explains is not): each query point's best reference
   point under the plan (row argmax of ``M_pq``) is a match, drawn with probability proportional to
   ``max_j M_pq[i, j] * c_p[i]``; a triple is kept only if it is rigid (its pairwise distances agree on both
   sides within 10 % of the object size, the usual RANSAC pre-filter) and not degenerate; Kabsch gives its pose;
2. **verify** every hypothesis (:func:`score_hypotheses`) by how well it explains both observations: the
   confidence-weighted share of points that land within ``tau`` of the other cloud, each counted with the
   appearance agreement of the two points (cosine of their frozen backbone features, clamped to [0, 1]); and
   a visibility test: points of one view moved into the other camera that would lie *in front of* that
   camera's measured depth (free space) are evidence against the pose, and the score is multiplied by the
   share of non-violating points.

Shapes: ``B`` pairs, ``H`` hypotheses, query points ``P [B, N, 3]``, reference points ``Q [B, M, 3]`` in mm,
hypotheses ``R [B, H, 3, 3], t [B, H, 3]`` mapping query to reference (``q ~= R p + t``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cogpose.geometry.alignment import weighted_umeyama
from cogpose.geometry.transforms import camera_roll

__all__ = [
    "SAMPLERS",
    "sample_hypotheses",
    "draw_triples",
    "plan_hypotheses",
    "fpfh_hypotheses",
    "grid_hypotheses",
    "refine_hypotheses",
    "roll_index",
    "score_hypotheses",
    "free_space_violation",
    "nearest_surface",
]

#: the ways :func:`sample_hypotheses` draws its minimal sets, by the same law: ``torch.multinomial`` or
#: :func:`draw_triples`
SAMPLERS = ("multinomial", "inverse_cdf")


def draw_triples(w: torch.Tensor, k: int, generator: torch.Generator | None = None, tries: int = 8) -> torch.Tensor:
    """``k`` triples of distinct indices per row of the weights ``w [B, N]`` (> 0): ``[B, k, 3]``, drawn as
    ``torch.multinomial(w, 3, replacement=False)`` draws them (each index with probability proportional to its
    weight among the indices not drawn yet), but without repeating the row ``k`` times.

    Each place is drawn with replacement by inverse CDF (one ``searchsorted`` into the row's cumulative weights)
    and redrawn while it repeats an earlier place (up to ``tries`` candidates); rejection keeps exactly the
    conditional law of a draw without replacement. The rare places without a fresh candidate among ``tries``
    (weight concentrated on one or two indices) are drawn from that law directly by ``torch.multinomial``.
    ``torch.multinomial`` on ``[B * k, N]`` rows costs ~9 ms at ``k = N = 1024`` on one CPU thread (it draws
    ``k * N`` exponentials); this costs ~0.3 ms.
    """
    B, N = w.shape
    if N < 3:
        raise ValueError(f"w: need at least 3 indices to draw a triple, got {N}")
    dev = w.device
    gen_dev = generator.device if generator is not None else dev  # the draws follow the generator's device
    cdf = w.double().cumsum(-1)  # [B, N]
    u = torch.rand(B, k * 3 * tries, generator=generator, dtype=torch.float64, device=gen_dev).to(dev)
    cand = torch.searchsorted(cdf, (u * cdf[:, -1:]).contiguous()).clamp_max(N - 1).view(B, k, 3, tries)
    out = torch.empty(B, k, 3, dtype=torch.long, device=dev)
    for place in range(3):
        c = cand[:, :, place]  # [B, k, tries]
        fresh = torch.ones_like(c, dtype=torch.bool)
        for before in range(place):
            fresh &= c != out[:, :, before, None]
        first = fresh.float().argmax(-1)  # the first fresh candidate (0 if none)
        out[:, :, place] = torch.gather(c, -1, first[..., None])[..., 0]
        miss = ~fresh.any(-1)  # [B, k]
        if bool(miss.any()):
            bi, ki = torch.nonzero(miss, as_tuple=True)
            ww = w[bi].clone()
            for before in range(place):
                ww.scatter_(1, out[bi, ki, before, None], 0.0)
            out[bi, ki, place] = torch.multinomial(ww.to(gen_dev), 1, generator=generator)[:, 0].to(dev)
    return out


def sample_hypotheses(
    P: torch.Tensor,
    Q: torch.Tensor,
    match_idx: torch.Tensor,
    match_w: torch.Tensor,
    n: int,
    size: torch.Tensor,
    generator: torch.Generator | None = None,
    rigidity: float = 0.1,
    oversample: int = 4,
    sampler: str = "multinomial",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` pose hypotheses per pair from minimal sets of 3 matches.

    Args:
        P: ``[B, N, 3]`` query points. Q: ``[B, M, 3]`` reference points.
        match_idx: ``[B, N]`` index into Q of each query point's match. match_w: ``[B, N]`` >= 0 sampling weights
            (0 for invalid points).
        n: hypotheses per pair. size: ``[B]`` object size (mm) for the rigidity test.
        oversample: triples drawn per kept hypothesis (the most rigid ``n`` are kept).
        sampler: how the triples are drawn, by the same law: ``"multinomial"`` (``torch.multinomial`` without
            replacement on the repeated weights; this function's default, the earlier behaviour) or
            ``"inverse_cdf"`` (:func:`draw_triples`, ~9 ms less per call at 1024 matches and 256 hypotheses on one
            CPU thread; other draws, so other hypotheses per pair; the estimator's default, ``PostConfig.sampler``).

    Returns:
        ``R [B, n, 3, 3]``, ``t [B, n, 3]`` and ``ok [B, n]`` (False where no rigid triple was found; those
        hypotheses are still valid rotations but should score low).
    """
    B, N, _ = P.shape
    K = n * oversample
    w = match_w.float().clamp_min(0) + 1e-12
    if sampler == "inverse_cdf":
        draws = draw_triples(w, K, generator=generator)  # [B, K, 3]
    elif sampler == "multinomial":
        draws = torch.multinomial(w.repeat_interleave(K, 0), 3, replacement=False, generator=generator).view(B, K, 3)
    else:
        raise ValueError(f"sampler: expected one of {SAMPLERS}, got {sampler!r}")
    bi = torch.arange(B, device=P.device)[:, None, None]
    p3 = P[bi, draws]  # [B, K, 3, 3]
    q3 = Q[bi, torch.gather(match_idx, 1, draws.view(B, -1)).view(B, K, 3)]
    pairs = ((0, 1), (0, 2), (1, 2))
    dp = torch.stack([(p3[:, :, a] - p3[:, :, b]).norm(dim=-1) for a, b in pairs], -1)
    dq = torch.stack([(q3[:, :, a] - q3[:, :, b]).norm(dim=-1) for a, b in pairs], -1)
    err = (dp - dq).abs().amax(-1) / size[:, None]  # [B, K]
    spread = torch.minimum(dp.amin(-1), dq.amin(-1)) / size[:, None]
    bad = (spread < 0.05).float() * 10.0  # nearly coincident points: no rotation information
    err = err + bad
    order = err.argsort(dim=1)[:, :n]  # the most rigid triples first
    sel = lambda x: torch.gather(x, 1, order.view(B, n, 1, 1).expand(B, n, 3, 3))  # noqa: E731
    p3, q3 = sel(p3), sel(q3)
    ok = torch.gather(err, 1, order) < rigidity
    ali = weighted_umeyama(p3.reshape(B * n, 3, 3), q3.reshape(B * n, 3, 3))
    return ali.R.view(B, n, 3, 3), ali.t.view(B, n, 3), ok


def plan_hypotheses(
    P: torch.Tensor,
    Q: torch.Tensor,
    M_pq: torch.Tensor,
    c_p: torch.Tensor,
    valid_p: torch.Tensor,
    valid_q: torch.Tensor,
    n: int,
    size: torch.Tensor,
    generator: torch.Generator | None = None,
    refit_tol: torch.Tensor | None = None,
    sampler: str = "multinomial",
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``n`` hypotheses ``R [n, 3, 3], t [n, 3]`` (query -> reference, mm) of ONE pair from its plan ``M_pq [N, M]``:
    each valid query point's most likely valid reference point is a match, drawn by ``max_j M_pq * c_p``
    (:func:`sample_hypotheses`). ``P [N, 3]``, ``Q [M, 3]`` (mm), ``c_p [N]``, ``valid_p [N]``, ``valid_q [M]``;
    ``size``: object size (mm, scalar tensor). With ``refit_tol`` (mm) each hypothesis is re-fitted on the
    matches it explains (:func:`refine_hypotheses`).

    Returns None when fewer than 3 matches have a weight.
    """
    M = M_pq.float().masked_fill(~valid_q[None, :], 0)
    mv, mj = M.max(-1)
    w = (mv * c_p.float()) * valid_p
    if int((w > 0).sum()) < 3:
        return None
    Rh, th, _ = sample_hypotheses(P[None], Q[None], mj[None], w[None], n, size[None], generator=generator,
                                  sampler=sampler)  # fmt: skip
    Rh, th = Rh[0], th[0]
    if refit_tol is not None:
        Rh, th, _ = refine_hypotheses(Rh, th, P[valid_p], Q[mj[valid_p]], w[valid_p], refit_tol)
    return Rh, th


def fpfh_hypotheses(
    P: torch.Tensor,
    P_valid: torch.Tensor,
    P_normals: torch.Tensor,
    Q: torch.Tensor,
    Q_valid: torch.Tensor,
    Q_normals: torch.Tensor,
    size: torch.Tensor,
    n: int,
    generator: torch.Generator | None = None,
    sampler: str = "multinomial",
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``n`` hypotheses (query -> reference, mm) from mutual FPFH matches of ONE pair's dense clouds
    ``P [1, N, 3]``, ``Q [1, M, 3]`` (with validity ``[1, N]`` / ``[1, M]`` and normals ``[1, N, 3]`` / ``[1, M, 3]``).

    Scales follow Open3D's global-registration recipe: FPFH radius 25 % of the object ``size`` (mm, scalar
    tensor). Returns None when fewer than 3 mutual matches exist.
    """
    from cogpose.geometry.fpfh import fpfh, mutual_matches

    radius = 0.25 * size
    fp = fpfh(P, P_normals, radius, P_valid)
    fq = fpfh(Q, Q_normals, radius, Q_valid)
    idx, mutual = mutual_matches(fp, fq, P_valid, Q_valid)
    if int(mutual.sum()) < 3:
        return None
    Rh, th, _ = sample_hypotheses(P, Q, idx, mutual.float(), n, size[None], generator=generator, sampler=sampler)
    return Rh[0], th[0]


def grid_hypotheses(
    P: torch.Tensor,
    P_valid: torch.Tensor,
    Q: torch.Tensor,
    Q_valid: torch.Tensor,
    Q_normals: torch.Tensor,
    size: torch.Tensor,
    n: int,
    n_src: int = 256,
    iters: int = 8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` hypotheses ``R [n, 3, 3], t [n, 3]`` (query -> reference, mm) of ONE pair from a global search.

    The rotations of :func:`~cogpose.geometry.transforms.rotation_grid`, each with the translation that maps the
    query's dense centroid onto the reference's, aligned by ``iters`` point-to-plane ICP steps of ``n_src`` query
    points onto the reference's dense cloud (wide gate: 30 % of the object size down to 3 %).

    Args:
        P, P_valid: ``[N, 3]``, ``[N]`` the query's dense cloud (random order). Q, Q_valid, Q_normals:
            ``[1, M, 3]``, ``[1, M]``, ``[1, M, 3]`` the reference's. size: object size (mm, scalar tensor).
    """
    from cogpose.geometry.icp import icp_point_to_plane
    from cogpose.geometry.transforms import rotation_grid

    src = P[P_valid][:n_src]  # the dense sample is in random order
    cp = src.mean(0)
    cq = Q[0][Q_valid[0]].mean(0)
    R0 = rotation_grid(n, device=src.device)
    t0 = cq[None] - (R0 @ cp[:, None])[..., 0]
    res = icp_point_to_plane(
        src[None].expand(n, -1, -1), Q.expand(n, -1, -1), Q_normals.expand(n, -1, -1),
        R0, t0, max_dist=0.3 * size, min_dist=0.03 * size, iters=iters, dst_valid=Q_valid.expand(n, -1),
    )  # fmt: skip
    return res.R.float(), res.t.float()


def refine_hypotheses(
    R: torch.Tensor,
    t: torch.Tensor,
    P: torch.Tensor,
    Qm: torch.Tensor,
    w: torch.Tensor,
    tol: torch.Tensor,
    iters: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Re-fit hypotheses ``R [H, 3, 3], t [H, 3]`` of ONE pair on their consensus sets.

    ``P [N, 3]`` query points, ``Qm [N, 3]`` their matched reference points, ``w [N]`` match weights; a match
    is in the consensus set of a hypothesis when ``|R p + t - q| < tol``. Each round solves the weighted Kabsch
    problem on the consensus set (hypotheses with fewer than 3 consensus matches are kept as they are).
    Returns the refined ``R, t`` and the consensus weight share ``[H]``.
    """
    H = R.shape[0]
    Pb, Qb = P[None].expand(H, -1, -1), Qm[None].expand(H, -1, -1)
    share = torch.zeros(H, dtype=P.dtype, device=P.device)
    for _ in range(int(iters)):
        res = (Pb @ R.transpose(-1, -2) + t[:, None] - Qb).norm(dim=-1)  # [H, N]
        inl = (res < tol).to(P.dtype) * w[None]
        ok = (res < tol).sum(-1) >= 3
        share = inl.sum(-1) / w.sum().clamp_min(1e-9)
        ali = weighted_umeyama(Pb, Qb, inl + 1e-12)
        R = torch.where(ok[:, None, None], ali.R, R)
        t = torch.where(ok[:, None], ali.t, t)
    return R, t, share


def free_space_violation(
    X_cam: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    margin: torch.Tensor,
) -> torch.Tensor:
    """Share of points ``X_cam [H, N, 3]`` (one camera's frame, mm) that project into the image and lie in front
    of its measured depth ``depth [Hi, Wi]`` (mm, 0 = none) by more than ``margin`` (scalar tensor) -> ``[H]``.

    Points that project outside the image or onto missing depth are not counted either way.
    """
    z = X_cam[..., 2]
    u = torch.round(X_cam[..., 0] / z.clamp_min(1e-6) * K[0, 0] + K[0, 2]).long()
    v = torch.round(X_cam[..., 1] / z.clamp_min(1e-6) * K[1, 1] + K[1, 2]).long()
    Hi, Wi = depth.shape
    inside = (u >= 0) & (u < Wi) & (v >= 0) & (v < Hi) & (z > 0)
    d = depth[v.clamp(0, Hi - 1), u.clamp(0, Wi - 1)]
    known = inside & (d > 0)
    viol = known & (z < d - margin)
    return viol.sum(-1).float() / known.sum(-1).clamp_min(1).float()


def nearest_surface(depth: Any, window: int, device: torch.device | str) -> torch.Tensor:
    """``[H, W]`` depth (mm, 0 = none) -> the smallest valid depth in a ``window`` x ``window`` neighbourhood
    (0 where the window holds none): the nearest measured surface around each pixel, for
    :func:`free_space_violation` (a window forgives a silhouette's pixel rounding)."""
    d = torch.as_tensor(np.asarray(depth), dtype=torch.float32, device=device)
    if window <= 1:
        return d
    # the min filter as a max filter of the negated depth (missing depth: -inf, never the max of a window holding
    # a measurement); separable: rows, then columns (the same values, fewer comparisons)
    neg = torch.where(d > 0, -d, torch.full_like(d, float("-inf")))[None, None]
    p = window // 2
    m = torch.nn.functional.max_pool2d(neg, (1, window), stride=1, padding=(0, p))
    m = torch.nn.functional.max_pool2d(m, (window, 1), stride=1, padding=(p, 0))[0, 0, : d.shape[0], : d.shape[1]]
    return torch.where(torch.isfinite(m), -m, torch.zeros_like(m))


def roll_index(R: torch.Tensor, K: int) -> torch.Tensor:
    """``[H]`` index ``k`` of the in-plane turn ``2 pi k / K`` of the query crop nearest the roll of hypotheses
    ``R [H, 3, 3]`` (query -> reference; :func:`cogpose.geometry.transforms.camera_roll`): the query turned by it
    looks most like the reference under that pose."""
    step = 2 * torch.pi / K
    return torch.round(camera_roll(R.float()) / step).long().remainder(K)


def score_hypotheses(
    R: torch.Tensor,
    t: torch.Tensor,
    P: torch.Tensor,
    Q: torch.Tensor,
    c_p: torch.Tensor,
    c_q: torch.Tensor,
    F_p: torch.Tensor | None,
    F_q: torch.Tensor | None,
    tau: torch.Tensor,
    vis: dict | None = None,
) -> torch.Tensor:
    """Verification score in [0, 1] of hypotheses ``R [H, 3, 3], t [H, 3]`` for ONE pair (module docstring).

    Args:
        P, Q: ``[N, 3]``, ``[M, 3]`` valid points (mm). c_p, c_q: ``[N]``, ``[M]`` confidences.
        F_p, F_q: ``[N, D]``, ``[M, D]`` unit-norm appearance features (None: geometry only). ``F_p`` may also be
            ``[K, N, D]``: the query described with its crop turned in-plane by ``2 pi k / K``
            (:mod:`cogpose.features.inplane`); each hypothesis then compares the roll nearest its own in-plane
            rotation (:func:`roll_index`), so that a right pose far from the reference's viewpoint is not judged on
            features the image rotation alone made differ.
        tau: inlier distance (mm, scalar tensor).
        vis: optional ``{"q_depth" [Hq, Wq], "q_K" [3, 3], "r_depth", "r_K", "margin", "power"}`` for the
            free-space test: the score is multiplied by the share of non-violating points (of both views) to
            ``power`` (default 1).

    Returns:
        ``[H]`` scores.
    """
    from cogpose.geometry.icp import NearestNeighbours

    H = R.shape[0]
    Xp = P @ R.transpose(-1, -2) + t[:, None]  # query points in the reference camera [H, N, 3]
    # reference points in the query camera: x_q = R^T (x_r - t)
    Xq = (Q[None] - t[:, None]) @ R
    # every hypothesis's points against one fixed cloud: one k-d tree query on the CPU, chunked cdist elsewhere
    # (only neighbours within tau count: the match's appearance enters the score only for inliers)
    d_pq, j = (v.view(H, -1) for v in NearestNeighbours(Q[None], None)(Xp.reshape(1, -1, 3), float(tau)))  # [H, N]
    d_qp, i = (v.view(H, -1) for v in NearestNeighbours(P[None], None)(Xq.reshape(1, -1, 3), float(tau)))  # [H, M]
    in_p = (d_pq < tau).float()
    in_q = (d_qp < tau).float()
    if F_p is not None and F_q is not None and F_p.ndim == 3:  # per hypothesis the query's roll nearest its own
        S = (F_p @ F_q.T).clamp(0, 1)  # [K, N, M]
        k = roll_index(R, F_p.shape[0])[:, None]  # [H, 1]
        N, M = S.shape[1:]
        sim_p = S[k, torch.arange(N, device=S.device)[None], j]  # [H, N]
        sim_q = S[k, i, torch.arange(M, device=S.device)[None]]  # [H, M]
        in_p, in_q = in_p * sim_p, in_q * sim_q
    elif F_p is not None and F_q is not None:
        S = (F_p @ F_q.T).clamp(0, 1)  # [N, M] appearance agreement, computed once for all hypotheses
        sim_p = torch.gather(S[None].expand(R.shape[0], -1, -1), 2, j[..., None])[..., 0]
        sim_q = torch.gather(S.T[None].expand(R.shape[0], -1, -1), 2, i[..., None])[..., 0]
        in_p, in_q = in_p * sim_p, in_q * sim_q
    s = 0.5 * ((in_p * c_p).sum(-1) / c_p.sum().clamp_min(1e-9) + (in_q * c_q).sum(-1) / c_q.sum().clamp_min(1e-9))
    if vis is not None:
        m = vis["margin"]
        v_q = free_space_violation(Xq, vis["q_depth"], vis["q_K"], m)
        v_r = free_space_violation(Xp, vis["r_depth"], vis["r_K"], m)
        s = s * ((1 - v_q) * (1 - v_r)) ** float(vis.get("power", 1.0))
    return s.clamp(0, 1)
