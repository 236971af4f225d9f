"""COG: confidence-aware optimal geometric correspondence (paper Sec. 3.2), one readable file.

Inputs (a collated pair dict, see docs/ARCHITECTURE.md; ``s`` in {``q``, ``r``}, q = query = the paper's P,
r = reference = the paper's Q)::

    {s}_points [B, N, 3]   points in that camera's frame (any unit: mm or m)
    {s}_valid  [B, N]      bool, False on padding
    {s}_coarse_idx [B, n]  FPS indices into the N points (coarse phase / sparse set of the fine phase)
    {s}_feats  [B, N, d_f] backbone features (d_f = conf.feat_dim; may be absent when feat_dim = 0)

Pipeline:

1. **Normalisation.** Each cloud is centred on its own valid centroid and both are divided by the same
   factor ``s = rms_radius(reference) / norm_radius``, so mm and m inputs give identical results. Poses are
   estimated in normalised coordinates and mapped back: ``q = R p + (s t_n + c_q - R c_p)``.
   *Units of alpha_g*: the losses' RBFs ``exp(-alpha_g d^2)`` are evaluated in these normalised units. The
   default ``norm_radius = 0.1`` makes a normalised object look like a ~10 cm object in metres, the regime of
   SAM-6D's metre-scale data for which the paper's ``alpha_g = 60`` was presumably chosen: the kernel is then
   nearly quadratic over the object (width ``1/sqrt(60) ~ 0.13`` = 1.3 radii), which gives the pose loss a
   global basin (our overfit test converges) but weak overlap discrimination in the pseudo labels (we measured
   ``phi_pose ~0.99`` on all points of an aligned pair). ``norm_radius = 1`` (SAM-6D-style radius units)
   gives a kernel of width 0.13 radius that separates overlapping from non-overlapping points sharply, but in
   our overfit runs the coarse phase then saturated (``phi_pose`` flat, no gradient at a 27 deg error) and the
   confidences collapsed to ~0.01. It is a conf entry; the RMS radius of the observed reference cloud is used
   because the CAD radius is unknown at test time and the RMS is robust to depth outliers at mask borders.
2. **Semantic head** on the backbone features ``F -> S [B, N, d_s]`` (STEGO head; trained by the STEGO loss;
   detached elsewhere when ``semantic.detach``).
3. **Coarse phase** on the ``n`` FPS points: input ``h = LocalGeometry(x) + W_f F``; ``num_blocks`` x
   (GeoTransformer geometric self-attention with the shared structure embedding, cross-attention); ``G =
   W_o h``; ``c = sigmoid(MLP(h))``; Eq. (2) kernel; Sinkhorn with marginals ``c / mean(c)`` (T iterations);
   joint Umeyama (Eq. 5) -> coarse ``(R, t)``.
4. **Fine phase** on all ``N`` points: the query is moved by the current pose (detached, as SAM-6D's fine
   stage); ``h = LocalGeometry(x) + PosEmb(x) + W_f F``; ``num_blocks`` x SAM-6D sparse-to-dense block
   (geometric self- and cross-attention on the sparse FPS subset, then linear attention dense <- sparse);
   confidences, kernel, OT and Umeyama give a pose increment which is composed with the current pose. The
   fine phase runs ``refine_iters`` times at inference (``train_refine_iters`` in training).

Outputs (``forward(batch) -> dict``):

    "coarse": stage dict (None when the fine phase started from a given ``init`` pose),
    "fine": [stage dict per refinement iteration],
    "R" [B, 3, 3], "t" [B, 3]: final pose query -> reference in input units (q ~= R p + t),
    "norm": {"center_p" [B, 3], "center_q" [B, 3], "scale" [B]},
    "semantic": {"S_p", "S_q" (not detached, coarse points), "F_p", "F_q", "valid_p", "valid_q"} or None.

A stage dict holds ``R, t`` (normalised coords, query -> reference, total pose), ``R_mm, t_mm`` (input
units), ``P, Q [B, *, 3]`` (normalised original points), ``valid_p, valid_q``, ``c_p, c_q`` (confidences),
``logit_p, logit_q``, ``w_p, w_q`` (= normalised confidences, the pose and loss weights), ``M_pq, M_qp``,
``log_plan``, ``S_p, S_q`` (as used in the kernel, or None) and ``ent``.
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Mapping

import torch
from torch import nn

from cogpose.config import deep_merge, to_namespace
from cogpose.geometry.alignment import joint_umeyama, robust_plan_umeyama
from cogpose.geometry.pointcloud import pairwise_sq_dist
from cogpose.matching.correspondence import MODES, ent, soft_correspondence
from cogpose.matching.sinkhorn import affinity_log_kernel, normalized_marginals
from cogpose.model.attention import TransformerLayer
from cogpose.model.geometric_embedding import (
    GeometricStructureEmbedding,
    LocalGeometryEncoder,
    PositionEmbedding,
)
from cogpose.model.heads import ConfidenceHead, SemanticHead

__all__ = ["COG", "default_conf", "small_conf", "make_conf"]

#: Paper-like defaults (GeoTransformer / SAM-6D widths; paper Sec. 4.1 hyper-parameters).
default_conf: dict[str, Any] = {
    "feat_dim": 0,  # d_f of the backbone features; 0 = geometry only (backbone "none")
    "hidden_dim": 256,
    "num_heads": 4,
    "dropout": 0.0,
    "norm_radius": 0.1,  # RMS radius of the normalised reference cloud (see module docstring)
    "embedding": {
        "dim": 256,  # width of the sinusoids of the structure embedding
        "sigma_d": 0.2,  # distance scale in units of norm_radius (SAM-6D: 0.2 of the object radius)
        "sigma_a": 15.0,  # degrees (GeoTransformer)
        "angle_k": 3,  # neighbours of the angular term (GeoTransformer)
    },
    "local_k": 16,  # neighbours of the per-point invariant descriptor
    "coarse": {"num_blocks": 3},  # (geometric self, cross) pairs (GeoTransformer / SAM-6D coarse: 3)
    "fine": {"num_blocks": 3, "sparse_self": "geo_self"},  # SAM-6D sparse-to-dense blocks
    # hidden: the semantic head's MLP width (0: max(dim, feat_dim // 2), STEGO-like); set when the feature input is
    # widened from a trained network (cogpose.features.described.widen_feature_input) to keep its old width
    "semantic": {"enabled": True, "dim": 64, "detach": True, "hidden": 0},
    "matching": {
        "mode": "confidence_ot",  # argmax | softmax | uniform_ot | confidence_ot | dustbin_ot
        "sinkhorn_iters": 2,  # paper T = 2
        "tau": 0.01,
        "lam": 3.0,  # semantic prior weight; 0 disables the prior in the kernel
        "semantic_prior": True,
        "eps": 1e-6,
        "dustbin_init": 1.0,
        # the fine pose at inference from the plan's hard matches, reweighted robustly this many times
        # (cogpose.geometry.alignment.robust_plan_umeyama; 0: the paper's soft joint Umeyama, Eq. 5), with the
        # residual scale robust_sigma x norm_radius. Off by default: the paper's inference is Eq. 5
        "robust_iters": 0,
        "robust_sigma": 0.3,
    },
    "refine_iters": 1,  # fine passes at inference (paper default t = 1)
    "train_refine_iters": 1,
    "detach_coarse_pose": True,
    "score_alpha": 60.0,  # RBF scale of the pose score (normalised units, = alpha_g)
}

#: A CPU-trainable configuration (2-core CPU, ~1 h; checkpoint of a few MB).
small_conf: dict[str, Any] = deep_merge(
    default_conf,
    {
        "hidden_dim": 64,
        "num_heads": 4,
        "embedding": {"dim": 32},
        "local_k": 12,
        "coarse": {"num_blocks": 2},
        "fine": {"num_blocks": 2},
        "semantic": {"dim": 32},
    },
)


def make_conf(conf: Mapping[str, Any] | None = None, base: Mapping[str, Any] | None = None) -> dict:
    """``base`` (default :data:`default_conf`) deep-merged with ``conf``; validates the ablation switches."""
    out = deep_merge(base if base is not None else default_conf, conf or {})
    if out["matching"]["mode"] not in MODES:
        raise ValueError(f"matching.mode must be one of {MODES}, got {out['matching']['mode']!r}")
    if int(out["matching"]["robust_iters"]) < 0 or not float(out["matching"]["robust_sigma"]) > 0:
        raise ValueError("matching.robust_iters must be >= 0 and matching.robust_sigma > 0, got "
                         f"{out['matching']['robust_iters']!r}, {out['matching']['robust_sigma']!r}")
    if out["hidden_dim"] % out["num_heads"]:
        raise ValueError("hidden_dim must be divisible by num_heads")
    if out["embedding"]["dim"] % 2:
        raise ValueError("embedding.dim must be even")
    return out


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x [B, N, ...]``, ``idx [B, n]`` -> ``[B, n, ...]``."""
    if x.ndim == 2:
        return torch.gather(x, 1, idx)
    return torch.gather(x, 1, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def _masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``x [B, N, 3]``, ``valid [B, N]`` -> ``[B, 3]``."""
    w = valid.to(x.dtype).unsqueeze(-1)
    return (x * w).sum(1) / w.sum(1).clamp_min(1)


class CoarsePhase(nn.Module):
    """Geometric transformer on the sparse FPS points -> ``(G_p, G_q, c_p, c_q, logit_p, logit_q)``."""

    def __init__(self, conf):
        super().__init__()
        d, h = conf.hidden_dim, conf.num_heads
        self.geo_in = LocalGeometryEncoder(d, conf.local_k, conf.norm_radius)
        self.feat_in = nn.Linear(conf.feat_dim, d) if conf.feat_dim > 0 else None
        e = conf.embedding
        self.embedding = GeometricStructureEmbedding(
            d, e.sigma_d * conf.norm_radius, e.sigma_a, e.angle_k, emb_dim=e.dim
        )
        self.self_layers = nn.ModuleList(
            [TransformerLayer(d, h, "geo_self", conf.dropout) for _ in range(conf.coarse.num_blocks)]
        )
        self.cross_layers = nn.ModuleList(
            [TransformerLayer(d, h, "cross", conf.dropout) for _ in range(conf.coarse.num_blocks)]
        )
        self.out_proj = nn.Linear(d, d)
        self.conf_head = ConfidenceHead(d)
        self.dustbin = nn.Parameter(torch.tensor(float(conf.matching.dustbin_init)))

    def forward(self, P, Q, F_p, F_q, vp, vq, sin_p, sin_q):
        h_p, h_q = self.geo_in(P, vp), self.geo_in(Q, vq)
        if self.feat_in is not None:
            h_p = h_p + self.feat_in(F_p.to(h_p.dtype))
            h_q = h_q + self.feat_in(F_q.to(h_q.dtype))
        r_p, r_q = self.embedding.factored(sin_p), self.embedding.factored(sin_q)
        for self_l, cross_l in zip(self.self_layers, self.cross_layers):
            h_p, h_q = self_l(h_p, r=r_p, key_valid=vp), self_l(h_q, r=r_q, key_valid=vq)
            # symmetric update (both directions read the features before the block; GeoTransformer is sequential)
            h_p, h_q = cross_l(h_p, h_q, key_valid=vq), cross_l(h_q, h_p, key_valid=vp)
        c_p, l_p = self.conf_head(h_p)
        c_q, l_q = self.conf_head(h_q)
        return self.out_proj(h_p), self.out_proj(h_q), c_p, c_q, l_p, l_q


class FinePhase(nn.Module):
    """SAM-6D-style sparse-to-dense transformer on all points -> ``(G_p, G_q, c_p, c_q, logit_p, logit_q)``."""

    def __init__(self, conf):
        super().__init__()
        d, h = conf.hidden_dim, conf.num_heads
        self.geo_in = LocalGeometryEncoder(d, conf.local_k, conf.norm_radius)
        self.pos = PositionEmbedding(d, conf.norm_radius)
        self.feat_in = nn.Linear(conf.feat_dim, d) if conf.feat_dim > 0 else None
        e = conf.embedding
        self.sparse_kind = conf.fine.sparse_self
        if self.sparse_kind not in ("geo_self", "self"):
            raise ValueError(f"fine.sparse_self must be 'geo_self' or 'self', got {self.sparse_kind!r}")
        self.embedding = (
            GeometricStructureEmbedding(d, e.sigma_d * conf.norm_radius, e.sigma_a, e.angle_k, emb_dim=e.dim)
            if self.sparse_kind == "geo_self"
            else None
        )
        nb = conf.fine.num_blocks
        self.self_layers = nn.ModuleList([TransformerLayer(d, h, self.sparse_kind, conf.dropout) for _ in range(nb)])
        self.cross_layers = nn.ModuleList([TransformerLayer(d, h, "cross", conf.dropout) for _ in range(nb)])
        self.dense_layers = nn.ModuleList([TransformerLayer(d, h, "linear", conf.dropout) for _ in range(nb)])
        self.out_proj = nn.Linear(d, d)
        self.conf_head = ConfidenceHead(d)
        self.dustbin = nn.Parameter(torch.tensor(float(conf.matching.dustbin_init)))

    def forward(self, P, Q, F_p, F_q, vp, vq, idx_p, idx_q, sin_p, sin_q):
        h_p = self.geo_in(P, vp) + self.pos(P)
        h_q = self.geo_in(Q, vq) + self.pos(Q)
        if self.feat_in is not None:
            h_p = h_p + self.feat_in(F_p.to(h_p.dtype))
            h_q = h_q + self.feat_in(F_q.to(h_q.dtype))
        svp, svq = _gather(vp, idx_p), _gather(vq, idx_q)
        if self.embedding is not None:
            # the sparse set is the coarse FPS subset: its (rigid-invariant) sinusoids are shared with the coarse phase
            r_p, r_q = self.embedding.factored(sin_p), self.embedding.factored(sin_q)
        else:
            r_p = r_q = None
        for self_l, cross_l, dense_l in zip(self.self_layers, self.cross_layers, self.dense_layers):
            s_p, s_q = _gather(h_p, idx_p), _gather(h_q, idx_q)
            if r_p is not None:
                s_p, s_q = self_l(s_p, r=r_p, key_valid=svp), self_l(s_q, r=r_q, key_valid=svq)
            else:
                s_p, s_q = self_l(s_p, key_valid=svp), self_l(s_q, key_valid=svq)
            s_p, s_q = cross_l(s_p, s_q, key_valid=svq), cross_l(s_q, s_p, key_valid=svp)
            h_p, h_q = dense_l(h_p, s_p, key_valid=svp), dense_l(h_q, s_q, key_valid=svq)
        c_p, l_p = self.conf_head(h_p)
        c_q, l_q = self.conf_head(h_q)
        return self.out_proj(h_p), self.out_proj(h_q), c_p, c_q, l_p, l_q


class COG(nn.Module):
    """The COG network. ``COG(conf)`` with ``conf`` deep-merged over :data:`default_conf`."""

    default_conf = default_conf

    def __init__(self, conf: Mapping[str, Any] | None = None):
        super().__init__()
        self.conf_dict = make_conf(conf)
        self.conf = conf_ns = to_namespace(self.conf_dict)
        self.use_semantic = bool(conf_ns.semantic.enabled and conf_ns.feat_dim > 0)
        self.semantic_head = SemanticHead(
            conf_ns.feat_dim, conf_ns.semantic.dim, int(getattr(conf_ns.semantic, "hidden", 0) or 0) or None
        ) if self.use_semantic else None
        self.coarse = CoarsePhase(conf_ns)
        self.fine = FinePhase(conf_ns)

    # ------------------------------------------------------------------ helpers
    def _match(self, phase, G_p, G_q, S_p, S_q, c_p, c_q, P, Q, vp, vq) -> dict:
        """Kernel (Eq. 2) -> correspondences -> joint Umeyama (Eq. 5), in normalised coordinates."""
        m = self.conf.matching
        use_prior = S_p is not None and m.semantic_prior and m.lam != 0
        # OT with tau = 0.01 and the SVD need float32: autocast is switched off for the whole solve
        with torch.autocast(device_type=P.device.type, enabled=False):
            f32 = lambda x: None if x is None else x.float()  # noqa: E731
            log_K = affinity_log_kernel(
                f32(G_p), f32(G_q), f32(S_p) if use_prior else None, f32(S_q) if use_prior else None,
                tau=m.tau, lam=m.lam, eps=m.eps,
            )  # fmt: skip
            corr = soft_correspondence(log_K, f32(c_p), f32(c_q), m.mode, m.sinkhorn_iters, phase.dustbin, vp, vq)
            # pose and loss weights: normalised confidences in every mode (the confidence branch is always trained)
            w_p, w_q = normalized_marginals(f32(c_p), vp), normalized_marginals(f32(c_q), vq)
            if m.robust_iters > 0 and phase is self.fine and not self.training:
                ali = robust_plan_umeyama(P.float(), Q.float(), corr.M_pq, corr.M_qp, w_p, w_q,
                                          m.robust_sigma * self.conf.norm_radius, m.robust_iters)  # fmt: skip
            else:
                ali = joint_umeyama(P.float(), Q.float(), corr.M_pq, corr.M_qp, w_p, w_q)
        return {
            "R": ali.R, "t": ali.t, "M_pq": corr.M_pq, "M_qp": corr.M_qp, "log_plan": corr.log_plan,
            "ot_w_p": corr.w_p, "ot_w_q": corr.w_q, "w_p": w_p, "w_q": w_q,
            "log_M_pq": corr.log_M_pq, "log_M_qp": corr.log_M_qp,
        }  # fmt: skip

    @staticmethod
    def _denorm(R, t, norm) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised pose -> input units: ``q = R p + (s t + c_q - R c_p)``."""
        c_p, c_q, s = norm["center_p"], norm["center_q"], norm["scale"]
        with torch.autocast(device_type=R.device.type, enabled=False):
            t_mm = s.unsqueeze(-1) * t.float() + c_q - (R.float() @ c_p.unsqueeze(-1)).squeeze(-1)
        return R, t_mm

    def normalize(self, batch: Mapping[str, torch.Tensor]) -> dict:
        """Centres and common scale: ``{"center_p" [B,3], "center_q" [B,3], "scale" [B]}``."""
        P, Q = batch["q_points"].float(), batch["r_points"].float()
        vp, vq = self._valid(batch, "q"), self._valid(batch, "r")
        c_p, c_q = _masked_mean(P, vp), _masked_mean(Q, vq)
        d2 = ((Q - c_q.unsqueeze(1)) ** 2).sum(-1)
        rms = ((d2 * vq).sum(-1) / vq.sum(-1).clamp_min(1)).sqrt()
        scale = (rms / self.conf.norm_radius).clamp_min(1e-9)
        return {"center_p": c_p, "center_q": c_q, "scale": scale}

    @staticmethod
    def _valid(batch, s) -> torch.Tensor:
        pts = batch[f"{s}_points"]
        v = batch.get(f"{s}_valid")
        if v is None:
            return torch.ones(pts.shape[:2], dtype=torch.bool, device=pts.device)
        return v.to(torch.bool)

    def _feats(self, batch, s, like: torch.Tensor) -> torch.Tensor:
        f = batch.get(f"{s}_feats")
        if self.conf.feat_dim == 0:
            return like.new_zeros(*like.shape[:2], 0)
        if f is None:
            raise ValueError(f"batch['{s}_feats'] is missing but the model expects feat_dim={self.conf.feat_dim}")
        if f.shape[-1] != self.conf.feat_dim:
            raise ValueError(f"batch['{s}_feats'] has d_f={f.shape[-1]}, the model expects {self.conf.feat_dim}")
        return f.float()

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        batch: Mapping[str, torch.Tensor],
        refine_iters: int | None = None,
        timer: Callable[[str], None] | None = None,
        init: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict:
        """Run coarse + fine phases on a collated pair batch (see the module docstring).

        ``refine_iters`` overrides the number of fine passes; ``timer(stage)`` (optional) is called after the
        ``"coarse"`` and ``"fine"`` stages (used by the estimator for per-stage timings).

        ``init = (R [B, 3, 3], t [B, 3])``: a starting pose query -> reference in input units (``q ~= R p + t``,
        e.g. the previous frame's pose when tracking). The coarse phase is then skipped (``out["coarse"]`` is
        ``None``) and the fine phase(s) start from ``init`` instead of the coarse pose.
        """
        conf = self.conf
        norm = self.normalize(batch)
        s = norm["scale"][:, None, None]
        P = (batch["q_points"].float() - norm["center_p"][:, None]) / s
        Q = (batch["r_points"].float() - norm["center_q"][:, None]) / s
        vp, vq = self._valid(batch, "q"), self._valid(batch, "r")
        F_p, F_q = self._feats(batch, "q", P), self._feats(batch, "r", Q)
        idx_p, idx_q = batch["q_coarse_idx"].long(), batch["r_coarse_idx"].long()

        S_p = S_q = None
        semantic = None
        if self.semantic_head is not None:
            S_p_full, S_q_full = self.semantic_head(F_p), self.semantic_head(F_q)
            semantic = {
                "S_p": _gather(S_p_full, idx_p), "S_q": _gather(S_q_full, idx_q),
                "F_p": _gather(F_p, idx_p), "F_q": _gather(F_q, idx_q),
                "valid_p": _gather(vp, idx_p), "valid_q": _gather(vq, idx_q),
            }  # fmt: skip
            if conf.semantic.detach:
                S_p, S_q = S_p_full.detach(), S_q_full.detach()
            else:
                S_p, S_q = S_p_full, S_q_full

        # ---- coarse phase on the FPS subset
        Pc, Qc = _gather(P, idx_p), _gather(Q, idx_q)
        vcp, vcq = _gather(vp, idx_p), _gather(vq, idx_q)
        Fc_p, Fc_q = _gather(F_p, idx_p), _gather(F_q, idx_q)
        Sc_p = None if S_p is None else _gather(S_p, idx_p)
        Sc_q = None if S_q is None else _gather(S_q, idx_q)
        # rigid-invariant sinusoids of the sparse sets, computed once and shared by both phases
        sin_p = self.coarse.embedding.sinusoids(Pc, vcp)
        sin_q = self.coarse.embedding.sinusoids(Qc, vcq)
        if init is not None:
            R0 = init[0].to(P.device).float()
            # normalised coordinates: Q_n = R P_n + (R c_p + t - c_q) / s
            t0 = ((R0 @ norm["center_p"].unsqueeze(-1)).squeeze(-1) + init[1].to(P.device).float()
                  - norm["center_q"]) / norm["scale"].unsqueeze(-1)
            if timer is not None:
                timer("coarse")
            fines = self._fine_passes(P, Q, F_p, F_q, vp, vq, idx_p, idx_q, sin_p, sin_q, S_p, S_q, norm, R0, t0,
                                      refine_iters)
            if not fines:
                raise ValueError("init: starting from a given pose needs at least one fine pass (refine_iters >= 1)")
            if timer is not None:
                timer("fine")
            return self._output(None, fines, norm, semantic)
        G_p, G_q, c_p, c_q, l_p, l_q = self.coarse(Pc, Qc, Fc_p, Fc_q, vcp, vcq, sin_p, sin_q)
        m = self._match(self.coarse, G_p, G_q, Sc_p, Sc_q, c_p, c_q, Pc, Qc, vcp, vcq)
        coarse = dict(
            m, P=Pc, Q=Qc, valid_p=vcp, valid_q=vcq, c_p=c_p, c_q=c_q, logit_p=l_p, logit_q=l_q, S_p=Sc_p, S_q=Sc_q
        )
        coarse["R_mm"], coarse["t_mm"] = self._denorm(m["R"], m["t"], norm)
        with torch.no_grad():  # a diagnostic: no autograd graph
            coarse["ent"] = ent(m["M_pq"], vcp)
        if timer is not None:
            timer("coarse")

        # ---- fine phase(s)
        R_cur, t_cur = coarse["R"], coarse["t"]
        if conf.detach_coarse_pose:
            R_cur, t_cur = R_cur.detach(), t_cur.detach()
        fines = self._fine_passes(P, Q, F_p, F_q, vp, vq, idx_p, idx_q, sin_p, sin_q, S_p, S_q, norm, R_cur, t_cur,
                                  refine_iters)
        if timer is not None:
            timer("fine")
        return self._output(coarse, fines, norm, semantic)

    def _fine_passes(self, P, Q, F_p, F_q, vp, vq, idx_p, idx_q, sin_p, sin_q, S_p, S_q, norm, R_cur, t_cur,
                     refine_iters) -> list[dict]:
        """The fine phase ``refine_iters`` times from the normalised pose ``(R_cur, t_cur)`` -> stage dicts."""
        if refine_iters is None:
            refine_iters = self.conf.train_refine_iters if self.training else self.conf.refine_iters
        fines = []
        for _ in range(int(refine_iters)):
            with torch.autocast(device_type=P.device.type, enabled=False):
                P_moved = P @ R_cur.transpose(-1, -2).float() + t_cur.unsqueeze(1).float()
            G_p, G_q, c_p, c_q, l_p, l_q = self.fine(P_moved, Q, F_p, F_q, vp, vq, idx_p, idx_q, sin_p, sin_q)
            m = self._match(self.fine, G_p, G_q, S_p, S_q, c_p, c_q, P_moved, Q, vp, vq)
            with torch.autocast(device_type=P.device.type, enabled=False):
                R_tot = m["R"] @ R_cur.float()
                t_tot = (m["R"] @ t_cur.float().unsqueeze(-1)).squeeze(-1) + m["t"]
            f = dict(m, P=P, Q=Q, valid_p=vp, valid_q=vq, c_p=c_p, c_q=c_q, logit_p=l_p, logit_q=l_q, S_p=S_p, S_q=S_q)
            f["R"], f["t"] = R_tot, t_tot
            f["R_mm"], f["t_mm"] = self._denorm(R_tot, t_tot, norm)
            with torch.no_grad():
                f["ent"] = ent(m["M_pq"], vp)
            fines.append(f)
            R_cur, t_cur = R_tot.detach(), t_tot.detach()
        return fines

    @staticmethod
    def _output(coarse: dict | None, fines: list[dict], norm: dict, semantic: dict | None) -> dict:
        last = fines[-1] if fines else coarse
        return {
            "coarse": coarse, "fine": fines, "R": last["R_mm"], "t": last["t_mm"],
            "norm": norm, "semantic": semantic,
        }  # fmt: skip

    @torch.no_grad()
    def score(self, out: Mapping[str, Any]) -> torch.Tensor:
        """Pose score in [0, 1] per pair ``[B]`` (see :func:`pose_score`)."""
        return pose_score(out["fine"][-1] if out["fine"] else out["coarse"], self.conf.score_alpha)

    def extra_repr(self) -> str:
        c = self.conf
        return f"hidden={c.hidden_dim}, heads={c.num_heads}, feat_dim={c.feat_dim}, mode={c.matching.mode}"

    def config(self) -> dict:
        return copy.deepcopy(self.conf_dict)


def pose_score(stage: Mapping[str, torch.Tensor], alpha: float = 60.0) -> torch.Tensor:
    r"""Pose score in [0, 1]: the confidence-weighted alignment of the two clouds under the estimated pose.

    With ``phi_i = exp(-alpha min_j ||R p_i + t - q_j||^2)`` (the ``phi_pose`` kernel of paper Eq. 7, in
    normalised coordinates) and the symmetric term for the reference, the score is
    ``0.5 * (mean_i c_p[i] phi_p[i] + mean_j c_q[j] phi_q[j])`` over valid points: high only when the network
    predicts a large overlap *and* the predicted overlap is actually aligned by the pose.
    """
    P, Q, R, t = stage["P"].float(), stage["Q"].float(), stage["R"].float(), stage["t"].float()
    vp, vq = stage["valid_p"], stage["valid_q"]
    with torch.autocast(device_type=P.device.type, enabled=False):
        Pp = P @ R.transpose(-1, -2) + t.unsqueeze(1)
        d2 = pairwise_sq_dist(Pp, Q)  # [B, N, M]
    big = torch.finfo(d2.dtype).max / 4
    d2 = d2.masked_fill(~(vp[:, :, None] & vq[:, None, :]), big)  # one pass over [B, N, M]
    phi_p = torch.exp(-alpha * d2.min(-1).values.clamp(max=1e4))
    phi_q = torch.exp(-alpha * d2.min(-2).values.clamp(max=1e4))
    sp = (stage["c_p"].float() * phi_p * vp).sum(-1) / vp.sum(-1).clamp_min(1)
    sq = (stage["c_q"].float() * phi_q * vq).sum(-1) / vq.sum(-1).clamp_min(1)
    return (0.5 * (sp + sq)).clamp(0, 1)
