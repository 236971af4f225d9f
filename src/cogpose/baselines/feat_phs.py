"""Training-free baseline of the paper's supplementary ("DINO+PHS"): feature matching + pose-hypothesis scoring.

The OT module of COG is replaced by one-to-one correspondences from frozen image features and the pose by
the best of 6000 hypotheses, "following the coarse pose selection strategy used in SAM-6D / UnoPose"
(supplementary, data-efficiency section). The steps:

1. Both views are sampled exactly like COG's inputs (:func:`cogpose.data.sampling.prepare_points`, 1024
   points, fixed seed) and cropped (:func:`cogpose.data.sampling.crop_around_mask`, 224 px); the backbone
   (:func:`cogpose.features.build_backbone`, ``"xfeat_mnv2"`` by default, ``"dinov2"`` for
   :class:`FeatPHSDinov2`) gives per-point features ``[N, d_f]``, L2-normalised here as a whole.
2. **One-to-one matching**: mutual nearest neighbours of the cosine similarity ``S = F_q F_r^T``; each match
   ``k`` has points ``(q_k, r_k)`` and similarity ``s_k``. Fewer than ``min_matches`` mutual matches fall back
   to the best ``min_matches`` row-wise nearest neighbours.
3. **Hypotheses** (SAM-6D's coarse stage samples correspondence triplets and solves each by SVD): ``6000``
   triplets of matches are drawn without replacement within a triplet, with probability proportional to
   ``max(s_k, 0)`` (Gumbel top-3, seeded), and solved in one batch by
   :func:`cogpose.geometry.alignment.weighted_umeyama` (``r -> q``, i.e. ``T_q_r``). Triplets that cannot
   define a rigid motion are discarded: an edge shorter than ``min_edge_rel`` of the object size, or edge
   lengths that differ between the two views by more than ``1 - edge_ratio`` (Open3D's edge-length checker).
4. **Scoring**: every hypothesis is scored on all matches by the similarity-weighted inlier fraction
   ``score = sum_k s_k [|R r_k + t - q_k| < tau] / sum_k s_k`` with ``tau = inlier_rel * size``; the best one
   wins (ties: smaller mean inlier distance).
5. **Refinement** (``refine``): ``"inliers"`` (default) re-fits weighted Umeyama on the inlier matches
   (weights ``s_k``) ``refine_iters`` times, kept only if it loses no inlier weight (up to rounding,
   :data:`SCORE_TOL`); ``"icp"`` additionally runs Open3D point-to-plane ICP on the sampled clouds; ``"none"``
   keeps the hypothesis.

``size`` is a robust object size of the reference samples: 2.5 times the 80th percentile of the point
distances to their median. Real masks contain up to ~10 % background points (ycbv_real), which make maxima
and high quantiles explode; calibrated once on the 52 ycbv_real views this size is 0.77-1.17 (median 0.98)
times the diameter of the outlier-free cloud (:func:`cogpose.baselines.common.load_cloud`), while twice the
95th percentile reached 2.4 times it. ``PoseResult.score`` is the final similarity-weighted inlier fraction (in [0, 1]).

Everything is batched torch on the backbone's device; 6000 hypotheses x 1024 matches take a few tens of
milliseconds on a CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cogpose.baselines.common import Timings, make_result
from cogpose.errors import InputError

__all__ = ["FeatPHS", "FeatPHSDinov2", "mutual_matches", "sample_triplets", "score_hypotheses", "robust_size"]

#: scores closer than this count as equal (one match weighs ``s_k / sum s``, ~1e-3 for 1024 points): rounding
#: noise of the weighted sums, not a lost inlier
SCORE_TOL = 1e-6


def robust_size(points: torch.Tensor, q: float = 0.8, factor: float = 2.5) -> torch.Tensor:
    """Robust object size of ``points [N, 3]``: ``factor * quantile_q(|p - median(p)|)`` (scalar tensor).

    The defaults approximate the diameter (module docstring) and ignore up to ~20 % outliers.
    """
    med = points.median(dim=0).values
    d = (points - med).norm(dim=-1)
    return factor * torch.quantile(d.double(), q).to(points.dtype)


def mutual_matches(
    feats_q: torch.Tensor, feats_r: torch.Tensor, valid_q: torch.Tensor, valid_r: torch.Tensor, min_matches: int = 16
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One-to-one matches by mutual nearest neighbours of the cosine similarity.

    Args:
        feats_q: ``[N, d]``; feats_r: ``[M, d]`` features (any scale, normalised here).
        valid_q: ``[N]`` bool; valid_r: ``[M]`` bool (padding excluded).
        min_matches: fall back to the ``min_matches`` most similar row-wise nearest neighbours if fewer
            mutual matches exist.

    Returns:
        ``(idx_q [K], idx_r [K], sim [K])``.
    """
    fq = torch.nn.functional.normalize(feats_q.float(), dim=-1)
    fr = torch.nn.functional.normalize(feats_r.float(), dim=-1)
    S = fq @ fr.T
    neg = torch.finfo(S.dtype).min
    S = S.masked_fill(~valid_q[:, None], neg).masked_fill(~valid_r[None, :], neg)
    best_r = S.argmax(dim=1)  # [N]
    best_q = S.argmax(dim=0)  # [M]
    iq = torch.arange(S.shape[0], device=S.device)
    mutual = (best_q[best_r] == iq) & valid_q & valid_r[best_r]
    if int(mutual.sum()) < min_matches:
        row = S.gather(1, best_r[:, None])[:, 0].masked_fill(~valid_q, neg)
        k = min(min_matches, int(valid_q.sum()))
        top = row.topk(k).indices
        mutual = torch.zeros_like(mutual)
        mutual[top] = True
    idx_q = iq[mutual]
    idx_r = best_r[mutual]
    return idx_q, idx_r, S[idx_q, idx_r]


def sample_triplets(weights: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` triplets of distinct indices ``[n, 3]`` drawn with probability ~ ``weights [K]`` (Gumbel top-3)."""
    K = weights.shape[0]
    if K < 3:
        raise InputError(f"matches: need at least 3 correspondences for a pose hypothesis, got {K}")
    logw = torch.log(weights.clamp_min(1e-6).float())
    u = torch.rand((n, K), generator=generator).to(weights.device)  # CPU generator: same draws on every device
    gumbel = -torch.log(-torch.log(u.clamp(1e-12, 1 - 1e-7)))
    return (logw[None, :] + gumbel).topk(3, dim=1).indices


def score_hypotheses(
    R: torch.Tensor, t: torch.Tensor, pr: torch.Tensor, pq: torch.Tensor, sim: torch.Tensor, tau: float, chunk: int = 2048
) -> tuple[torch.Tensor, torch.Tensor]:
    """Similarity-weighted inlier fraction of each hypothesis.

    Squared residuals are expanded into matrix products so no ``[H, K, 3]`` tensor is built:
    with centred points ``r' = r - c_r``, ``q' = q - c_q`` and ``t' = t + R c_r - c_q``,
    ``|R r' + t' - q'|^2 = |r'|^2 + |q'|^2 + |t'|^2 + 2 (R^T t') . r' - 2 t' . q' - 2 vec(R) . vec(q' r'^T)``.

    Args:
        R: ``[H, 3, 3]``, t: ``[H, 3]`` hypotheses mapping reference -> query.
        pr, pq: matched reference / query points ``[K, 3]``; sim: ``[K]`` match weights (negative -> 0).
        tau: inlier distance (mm).

    Returns:
        ``(score [H] in [0, 1], mean inlier distance [H])``.
    """
    dt = R.dtype
    pr, pq = pr.to(dt), pq.to(dt)
    w = sim.to(dt).clamp_min(0)
    wsum = w.sum().clamp_min(1e-12)
    c_r, c_q = pr.mean(0), pq.mean(0)
    r, q = pr - c_r, pq - c_q
    rr, qq = (r * r).sum(-1), (q * q).sum(-1)  # [K]
    qr = (q[:, :, None] * r[:, None, :]).reshape(-1, 9)  # [K, 9] vec(q r^T), row-major like R.reshape(9)
    scores, errs = [], []
    for s in range(0, R.shape[0], chunk):
        Rc = R[s : s + chunk]
        tc = t[s : s + chunk] + (Rc @ c_r) - c_q  # [h, 3]
        Rt_t = (Rc.transpose(1, 2) @ tc[:, :, None])[:, :, 0]  # [h, 3]
        d2 = rr[None] + qq[None] + (tc * tc).sum(-1, keepdim=True) + 2 * Rt_t @ r.T - 2 * tc @ q.T - 2 * Rc.reshape(-1, 9) @ qr.T
        d = d2.clamp_min(0).sqrt()
        inl = (d < tau).to(dt)
        scores.append(inl @ w / wsum)
        errs.append((d * inl).sum(-1) / inl.sum(-1).clamp_min(1.0))
    return torch.cat(scores), torch.cat(errs)


class FeatPHS:
    """Feature matching + pose-hypothesis scoring (module docstring), training-free.

    Args:
        backbone: backbone name for :func:`cogpose.features.build_backbone` (``"xfeat_mnv2"``) or an
            already built backbone module (``.dim``, ``forward(images, uv)``).
        backbone_opts: options passed to ``build_backbone``.
        n_points: points sampled per view (1024, as COG).
        crop_size, crop_pad: image crop (224, 0.1, as COG).
        n_hypotheses: triplet hypotheses (6000, as the paper).
        inlier_rel: inlier distance relative to the object size (0.1).
        min_edge_rel: shortest allowed triplet edge relative to the size (0.1).
        edge_ratio: minimum ratio of corresponding triplet edge lengths (0.8).
        min_matches: minimum number of matches (16; see :func:`mutual_matches`).
        refine: ``"inliers"`` (default), ``"icp"`` (needs open3d) or ``"none"``.
        refine_iters: inlier re-fits (2).
        seed: seed of point sampling and triplet sampling (0).
        device: device of the backbone and of all computations (``None``: the backbone's / CPU).
    """

    name = "feat_phs"
    default_backbone = "xfeat_mnv2"

    def __init__(
        self,
        backbone: Any = None,
        backbone_opts: dict[str, Any] | None = None,
        n_points: int = 1024,
        crop_size: int = 224,
        crop_pad: float = 0.1,
        n_hypotheses: int = 6000,
        inlier_rel: float = 0.1,
        min_edge_rel: float = 0.1,
        edge_ratio: float = 0.8,
        min_matches: int = 16,
        refine: str = "inliers",
        refine_iters: int = 2,
        seed: int = 0,
        device: str | torch.device | None = None,
    ) -> None:
        if refine not in ("inliers", "icp", "none"):
            raise InputError(f"refine: must be 'inliers', 'icp' or 'none', got {refine!r}")
        if n_hypotheses < 1:
            raise InputError(f"n_hypotheses: must be >= 1, got {n_hypotheses}")
        if backbone is None:
            backbone = self.default_backbone
        if isinstance(backbone, str):
            from cogpose.features import build_backbone

            opts = dict(backbone_opts or {})
            if device is not None:
                opts["device"] = device
            backbone = build_backbone(backbone, **opts)
        elif device is not None and isinstance(backbone, torch.nn.Module):
            backbone = backbone.to(device)
        if int(getattr(backbone, "dim", 0)) <= 0:
            raise InputError("backbone: feat_phs matches image features; the backbone has dimension 0 (use another one)")
        self.backbone = backbone
        self.n_points = int(n_points)
        self.crop_size = int(crop_size)
        self.crop_pad = float(crop_pad)
        self.n_hypotheses = int(n_hypotheses)
        self.inlier_rel = float(inlier_rel)
        self.min_edge_rel = float(min_edge_rel)
        self.edge_ratio = float(edge_ratio)
        self.min_matches = int(min_matches)
        self.refine = refine
        self.refine_iters = int(refine_iters)
        self.seed = int(seed)
        if refine == "icp":
            from cogpose.baselines.common import require_open3d

            require_open3d()

    @property
    def device(self) -> torch.device:
        first = next(iter(list(self.backbone.parameters()) + list(self.backbone.buffers())), None) if isinstance(self.backbone, torch.nn.Module) else None
        return first.device if first is not None else torch.device("cpu")

    # ------------------------------------------------------------------ pieces
    def _side(self, view: Any, name: str, generator: torch.Generator):
        from cogpose.data.sampling import crop_around_mask, prepare_points

        ps = prepare_points(np.asarray(view.depth), np.asarray(view.K), np.asarray(view.mask), n_fine=self.n_points, n_coarse=min(256, self.n_points), generator=generator, name=name)
        crop, uv_crop = crop_around_mask(np.asarray(view.rgb), np.asarray(view.mask), ps.uv, size=self.crop_size, pad=self.crop_pad)
        return ps, crop, uv_crop

    def _features(self, crop_q, uv_q, crop_r, uv_r) -> tuple[torch.Tensor, torch.Tensor]:
        dev = self.device
        images = torch.from_numpy(np.stack([crop_q, crop_r])).to(dev)
        uv = torch.from_numpy(np.stack([uv_q, uv_r])).to(dev)
        with torch.no_grad():
            feats = self.backbone(images, uv)
        return feats[0], feats[1]

    def _hypotheses(self, pr: torch.Tensor, pq: torch.Tensor, sim: torch.Tensor, size: float, generator: torch.Generator):
        """Triplet hypotheses ``(R [H, 3, 3], t [H, 3], ok [H])``."""
        from cogpose.geometry.alignment import weighted_umeyama

        tri = sample_triplets(sim.clamp_min(0) + 1e-3, self.n_hypotheses, generator=generator)  # [H, 3]
        X, Y = pr[tri], pq[tri]  # [H, 3, 3]
        pairs = [(0, 1), (1, 2), (2, 0)]
        ex = torch.stack([(X[:, a] - X[:, b]).norm(dim=-1) for a, b in pairs], -1)
        ey = torch.stack([(Y[:, a] - Y[:, b]).norm(dim=-1) for a, b in pairs], -1)
        ratio = torch.minimum(ex, ey) / torch.maximum(ex, ey).clamp_min(1e-9)
        ok = (ratio >= self.edge_ratio).all(-1) & (torch.minimum(ex, ey) >= self.min_edge_rel * size).all(-1)
        ali = weighted_umeyama(X.double(), Y.double())
        return ali.R.to(pr.dtype), ali.t.to(pr.dtype), ok

    def _refit(self, R, t, pr, pq, sim, tau):
        from cogpose.geometry.alignment import weighted_umeyama

        for _ in range(self.refine_iters):
            d = ((pr @ R.T + t) - pq).norm(dim=-1)
            inl = d < tau
            if int(inl.sum()) < 3:
                break
            w = sim.clamp_min(1e-6) * inl.to(sim.dtype)
            ali = weighted_umeyama(pr.double()[None], pq.double()[None], w.double()[None])
            R, t = ali.R[0].to(pr.dtype), ali.t[0].to(pr.dtype)
        return R, t

    def _refit_icp(self, T: np.ndarray, pts_r: np.ndarray, pts_q: np.ndarray, size: float) -> np.ndarray:
        from cogpose.baselines.common import estimate_normals, icp_point_to_plane, to_o3d

        src = estimate_normals(to_o3d(pts_r), 0.05 * size)
        tgt = estimate_normals(to_o3d(pts_q), 0.05 * size)
        T2, _, _, _ = icp_point_to_plane(src, tgt, T, [0.04 * size, 0.02 * size], 50)
        return T2

    # ------------------------------------------------------------------ API
    def estimate(self, query: Any, reference: Any):
        """Estimate ``T_q_r`` from two masked RGB-D views; returns a :class:`~cogpose.estimator.PoseResult`."""
        timings = Timings()
        gen = torch.Generator().manual_seed(self.seed)
        with timings.section("sampling"):
            ps_q, crop_q, uv_q = self._side(query, "query", gen)
            ps_r, crop_r, uv_r = self._side(reference, "reference", gen)
        with timings.section("features"):
            f_q, f_r = self._features(crop_q, uv_q, crop_r, uv_r)
        dev = f_q.device
        with timings.section("matching"):
            P_q = torch.from_numpy(ps_q.points).to(dev, torch.float32)
            P_r = torch.from_numpy(ps_r.points).to(dev, torch.float32)
            v_q = torch.from_numpy(ps_q.valid).to(dev)
            v_r = torch.from_numpy(ps_r.valid).to(dev)
            iq, ir, sim = mutual_matches(f_q, f_r, v_q, v_r, self.min_matches)
            pq, pr = P_q[iq], P_r[ir]
            size = float(robust_size(P_r[v_r]))
            tau = self.inlier_rel * size
        with timings.section("hypotheses"):
            R, t, ok = self._hypotheses(pr, pq, sim, size, gen)
            raw, err = score_hypotheses(R, t, pr, pq, sim, tau)
            n_ok = int(ok.sum())
            # rigid-consistent triplets only (all of them if none is); ties -> smaller mean inlier distance
            score = torch.where(ok, raw, torch.full_like(raw, -1.0)) if n_ok > 0 else raw
            best = int((score - 1e-6 * (err / max(tau, 1e-9))).argmax())
            R_b, t_b = R[best], t[best]
        with timings.section("refine"):
            if self.refine in ("inliers", "icp"):
                R_f, t_f = self._refit(R_b, t_b, pr, pq, sim, tau)
                # keep the re-fit only if it does not lose inliers (it minimises squared, not counted, error).
                # Both poses are scored in one call and compared up to SCORE_TOL: the same inlier set scored in
                # two differently shaped batches sums in a different order (BLAS kernel, CPU instruction set),
                # and an exact ">=" then dropped the re-fit on the last bit, keeping the raw 3-point hypothesis.
                both, _ = score_hypotheses(torch.stack([R_b, R_f]), torch.stack([t_b, t_f]), pr, pq, sim, tau)
                if float(both[1]) >= float(both[0]) - SCORE_TOL:
                    R_b, t_b = R_f, t_f
            T = np.eye(4)
            T[:3, :3] = R_b.double().cpu().numpy()
            T[:3, 3] = t_b.double().cpu().numpy()
            pts_q = ps_q.points[ps_q.valid].astype(np.float64)
            pts_r = ps_r.points[ps_r.valid].astype(np.float64)
            if self.refine == "icp":
                T = self._refit_icp(T, pts_r, pts_q, size)
            T = np.array(T, dtype=np.float64)  # writable copy (Open3D returns read-only arrays)
            Rf = torch.from_numpy(T[:3, :3].copy()).to(dev, pr.dtype)[None]
            tf = torch.from_numpy(T[:3, 3].copy()).to(dev, pr.dtype)[None]
            final_score, final_err = score_hypotheses(Rf, tf, pr, pq, sim, tau)
        extra = {
            "n_matches": int(iq.numel()),
            "n_valid_hypotheses": n_ok,
            "hypothesis_score": float(score[best]),
            "inlier_mm": tau,
            "size_mm": size,
            "mean_inlier_dist_mm": float(final_err[0]),
            "backbone": type(self.backbone).__name__,
        }
        return make_result(T, float(final_score[0]), pts_q, pts_r, timings.finish(), extra)


class FeatPHSDinov2(FeatPHS):
    """:class:`FeatPHS` with the paper's DINOv2 ViT-S/14 features (``backbone="dinov2"``; the paper's "DINO+PHS")."""

    name = "feat_phs_dinov2"
    default_backbone = "dinov2"
