r"""COG training losses (paper Sec. 3.2, Eqs. 3-11; supplementary A.2-A.3).

For every stage (coarse, and each fine refinement iteration) with normalised query / reference points
``P [B, N, 3]``, ``Q [B, M, 3]``, row-stochastic ``M_pq, M_qp``, pose ``(R, t)`` (query -> reference,
``q ~= R p + t``), confidences ``c`` and normalised weights ``w = c / mean(c)``:

* ``L_cycl = mean_i w_p (1 - phi_cycl(P, M_pq M_qp P)) + mean_j w_q (1 - phi_cycl(Q, M_qp M_pq Q))`` with
  ``phi_cycl = exp(-alpha_g ||x - x_rec||^2)`` (Eqs. 3-4).
* ``L_pose`` unsupervised: ``mean_i w_p (1 - phi_pose(P, Q_pred)) + mean_j w_q (1 - phi_pose(Q, P_pred))``
  with the Chamfer RBF ``phi_pose(X, Y)_i = exp(-alpha_g min_j ||X_i - Y_j||^2)`` (Eqs. 6-7).
  Supervised (``supervised: true``, rows with ``has_gt``): the same weighted form with the point-wise distance
  between the points moved by the predicted and by the GT pose (paper Sec. 4.1).
* ``L_sem = mean_i w_p (1 - phi_sem(M_pq, S_p, S_q)) + mean_j w_q (1 - phi_sem(M_qp, S_q, S_p))`` with
  ``phi_sem(M, U, V)_i = sum_j M_ij exp(-alpha_f (1 - cos(U_i, V_j)))`` (Eqs. 8-9).
* ``L_conf = BCE(c_p, detach(z_p)) + BCE(c_q, detach(z_q))`` with ``z = phi_cycl * phi_pose * phi_sem``
  (Eqs. 10-11). ``phi_pose`` in ``z`` is always the Chamfer kernel under the predicted pose (an overlap
  indicator; the supervised variant only changes ``L_pose``). ``phi_sem = 1`` without semantics.
* ``L_stego`` (once per batch, on the coarse points): STEGO's correspondence-distillation loss that trains the
  semantic head: for a pair of point sets with frozen backbone features ``f`` and head outputs ``s``,
  ``L = -mean_ij clamp(cos(s_i, s_j), 0, 0.8) * (Fc_ij - b)`` where ``Fc`` is ``cos(f_i, f_j)`` centred per row
  (STEGO's "pointwise" option) and ``b`` a shift; applied to (query, query) and (reference, reference) pairs
  (STEGO's intra-image term), to (query, reference) (the same object seen twice, STEGO's positive
  inter-image term) and to (query, reference of the next batch item) when it is another object (STEGO's
  negative term). Default shifts / weights follow STEGO's published configs, which were tuned for DINO ViT
  features; they are exposed in the conf.

Total: ``sum_stages (gamma_cycl L_cycl + gamma_pose L_pose + gamma_sem L_sem + gamma_conf L_conf)
+ gamma_stego L_stego`` with the paper's gammas (0.5, 1, 1, 10) and ``alpha_g = 60``, ``alpha_f = 4`` (in the
model's normalised coordinates, see :mod:`cogpose.model.cog`).

Weights ``w`` are *not* detached by default (the paper does not say so; gradients through ``w`` let the weighted
losses re-distribute confidence, the mean normalisation prevents collapse); ``detach_weights: true``
detaches them. Means run over valid (non-padded) points only.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
import torch.nn.functional as F

from cogpose.config import deep_merge
from cogpose.geometry.pointcloud import pairwise_sq_dist
from cogpose.geometry.transforms import rotation_error_deg
from cogpose.matching.correspondence import delta_marginal

__all__ = ["default_loss_conf", "compute_losses", "stage_losses", "stego_loss", "gt_pose_normalized"]

default_loss_conf: dict[str, Any] = {
    "alpha_g": 60.0,
    "alpha_f": 4.0,
    "gamma_cycl": 0.5,
    "gamma_pose": 1.0,
    "gamma_sem": 1.0,
    "gamma_conf": 10.0,
    "gamma_stego": 1.0,
    "use_cycl": True,  # ablation: L_cycl on/off
    "use_sem": True,  # ablation: L_sem on/off
    "use_stego": True,
    "supervised": False,  # GT point-wise L_pose instead of the Chamfer RBF
    "detach_weights": False,
    # Optional GT correspondence loss (off in the paper's recipes): cross-entropy of the row-normalised plan at the
    # GT nearest neighbour, as the supervised matching losses of GeoTransformer / SAM-6D. Used by the CPU recipe of
    # the shipped checkpoint to get a useful model within ~2k steps (see configs/train_cpu_ship.yaml).
    "gamma_match": 0.0,
    "match_radius": 0.02,  # normalised units (reference RMS radius = norm_radius = 0.1): 20 % of the radius
    # targets of L_conf: "pseudo" (the paper: z = phi_cycl phi_pose phi_sem, detached) or, for pairs with a GT
    # pose, "gt_overlap": 1 where the GT-moved point has a partner in the other cloud within match_radius, else 0
    # (supervised variant only). Why: with alpha_g = 60 in normalised units phi_pose is ~0.94 on every point
    # (measured in the wide-baseline run, runs/cpu_wide, steps 0-1600: mean label 0.82 at 30-50 % true overlap),
    # so the pseudo labels never teach the confidences where the overlap is.
    "conf_label": "pseudo",
    "coarse_weight": 1.0,
    "fine_weight": 1.0,
    "stego": {
        "pos_intra_shift": 0.18,
        "pos_inter_shift": 0.12,
        "neg_inter_shift": 0.46,
        "pos_intra_weight": 0.67,
        "pos_inter_weight": 1.0,
        "neg_inter_weight": 0.63,
    },
}

_BIG = 1e4


def _resolve_conf(conf: Mapping[str, Any] | None) -> dict:
    if conf is None:
        return deep_merge(default_loss_conf, {})
    if "loss" in conf and isinstance(conf["loss"], Mapping):
        conf = conf["loss"]
    return deep_merge(default_loss_conf, conf)


def _vmean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``x [B, N]`` over valid points -> ``[B]``."""
    vf = valid.to(x.dtype)
    return (x * vf).sum(-1) / vf.sum(-1).clamp_min(1)


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.normalize(a.float(), dim=-1) @ F.normalize(b.float(), dim=-1).transpose(-1, -2)


def gt_pose_normalized(batch: Mapping[str, torch.Tensor], norm: Mapping[str, torch.Tensor]):
    """GT query -> reference pose in the model's normalised coordinates from ``batch["T_q_r"]`` (mm).

    ``T_q_r`` maps reference to query; its inverse ``R = R_qr^T, t = -R_qr^T t_qr`` maps query to reference,
    and with ``p_n = (p - c_p) / s``, ``q_n = (q - c_q) / s``: ``t_n = (R c_p + t - c_q) / s``.
    Returns ``(R [B, 3, 3], t_n [B, 3])``.
    """
    T = batch["T_q_r"].float()
    R_qr, t_qr = T[:, :3, :3], T[:, :3, 3]
    R = R_qr.transpose(-1, -2)
    t = -(R @ t_qr.unsqueeze(-1)).squeeze(-1)
    c_p, c_q, s = norm["center_p"].float(), norm["center_q"].float(), norm["scale"].float()
    t_n = ((R @ c_p.unsqueeze(-1)).squeeze(-1) + t - c_q) / s.unsqueeze(-1)
    return R, t_n


def _has_gt(batch: Mapping[str, torch.Tensor], B: int, device) -> torch.Tensor:
    if "T_q_r" not in batch:
        return torch.zeros(B, dtype=torch.bool, device=device)
    hg = batch.get("has_gt")
    if hg is None:
        return torch.ones(B, dtype=torch.bool, device=device)
    return torch.as_tensor(hg, device=device).to(torch.bool).reshape(B)


def stage_losses(
    stage: Mapping[str, torch.Tensor],
    conf: Mapping[str, Any],
    gt: tuple[torch.Tensor, torch.Tensor] | None = None,
    has_gt: torch.Tensor | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Per-stage terms ``{cycl, pose, sem, conf}`` (scalars) and kernels ``{z_p, z_q, phi_*}`` (detached).

    Always evaluated in float32 (autocast off): Chamfer distances and RBFs are precision-sensitive.
    """
    with torch.autocast(device_type=stage["P"].device.type, enabled=False):
        return _stage_losses(stage, conf, gt, has_gt)


def _stage_losses(stage, conf, gt, has_gt):
    ag, af = float(conf["alpha_g"]), float(conf["alpha_f"])
    P, Q = stage["P"].float(), stage["Q"].float()
    R, t = stage["R"].float(), stage["t"].float()
    vp, vq = stage["valid_p"], stage["valid_q"]
    M_pq, M_qp = stage["M_pq"].float(), stage["M_qp"].float()
    w_p, w_q = stage["w_p"].float(), stage["w_q"].float()
    if conf["detach_weights"]:
        w_p, w_q = w_p.detach(), w_q.detach()

    # cycle consistency (Eqs. 3-4)
    P_rec = M_pq @ (M_qp @ P)
    Q_rec = M_qp @ (M_pq @ Q)
    phi_cycl_p = torch.exp(-ag * ((P - P_rec) ** 2).sum(-1))
    phi_cycl_q = torch.exp(-ag * ((Q - Q_rec) ** 2).sum(-1))

    # pose: Chamfer RBF (Eqs. 6-7); ||P_i - Q_pred_j|| = ||P_pred_i - Q_j|| for a rigid motion
    P_pred = P @ R.transpose(-1, -2) + t.unsqueeze(1)
    d2 = pairwise_sq_dist(P_pred, Q)
    d2 = d2.masked_fill(~(vp[:, :, None] & vq[:, None, :]), _BIG)  # one pass over [B, N, M]
    phi_pose_p = torch.exp(-ag * d2.min(-1).values)
    phi_pose_q = torch.exp(-ag * d2.min(-2).values)
    if conf["supervised"] and gt is not None:
        R_gt, t_gt = gt
        P_gt = P @ R_gt.transpose(-1, -2) + t_gt.unsqueeze(1)
        Q_pred = (Q - t.unsqueeze(1)) @ R  # reference moved to the query frame by the prediction
        Q_gt = (Q - t_gt.unsqueeze(1)) @ R_gt
        sup_p = torch.exp(-ag * ((P_pred - P_gt) ** 2).sum(-1))
        sup_q = torch.exp(-ag * ((Q_pred - Q_gt) ** 2).sum(-1))
        hg = has_gt[:, None] if has_gt is not None else torch.ones_like(sup_p[:, :1], dtype=torch.bool)
        lp_p, lp_q = torch.where(hg, sup_p, phi_pose_p), torch.where(hg, sup_q, phi_pose_q)
    else:
        lp_p, lp_q = phi_pose_p, phi_pose_q

    label_mode = conf.get("conf_label", "pseudo")
    if label_mode not in ("pseudo", "gt_overlap"):
        raise ValueError(f"loss.conf_label must be 'pseudo' or 'gt_overlap', got {label_mode!r}")
    use_match = float(conf.get("gamma_match", 0.0)) > 0 and gt is not None
    # GT-moved query points vs reference points: one distance matrix for the match loss and the overlap labels
    d2_gt = _gt_sq_dist(P, Q, vp, vq, gt) if gt is not None and (use_match or label_mode == "gt_overlap") else None
    match_term = None
    if use_match:
        match_term = _gt_match_loss(stage, P, Q, vp, vq, gt, has_gt, float(conf["match_radius"]), d2=d2_gt)

    # semantics (Eqs. 8-9)
    S_p, S_q = stage.get("S_p"), stage.get("S_q")
    if S_p is not None and S_q is not None and S_p.shape[-1] > 0:
        sim = torch.exp(-af * (1 - _cos(S_p, S_q)))  # [B, N, M]
        phi_sem_p = (M_pq * sim).sum(-1)
        phi_sem_q = (M_qp * sim.transpose(-1, -2)).sum(-1)
        has_sem = True
    else:
        phi_sem_p, phi_sem_q = torch.ones_like(phi_cycl_p), torch.ones_like(phi_cycl_q)
        has_sem = False

    def weighted(phi_p, phi_q):
        return (_vmean(w_p * (1 - phi_p), vp) + _vmean(w_q * (1 - phi_q), vq)).mean()

    zero = P.sum() * 0
    terms = {
        "cycl": weighted(phi_cycl_p, phi_cycl_q) if conf["use_cycl"] else zero,
        "pose": weighted(lp_p, lp_q),
        "sem": weighted(phi_sem_p, phi_sem_q) if (conf["use_sem"] and has_sem) else zero,
    }
    if match_term is not None:
        terms["match"] = match_term
    # confidence (Eqs. 10-11): BCE against detached pseudo labels
    z_p = (phi_cycl_p * phi_pose_p * phi_sem_p).detach().clamp(0, 1)
    z_q = (phi_cycl_q * phi_pose_q * phi_sem_q).detach().clamp(0, 1)
    if label_mode == "gt_overlap" and d2_gt is not None:
        r2 = float(conf["match_radius"]) ** 2
        hg = has_gt[:, None] if has_gt is not None else torch.ones_like(z_p[:, :1], dtype=torch.bool)
        z_p = torch.where(hg, (d2_gt.min(-1).values < r2).float(), z_p)
        z_q = torch.where(hg, (d2_gt.min(-2).values < r2).float(), z_q)
    if "logit_p" in stage:
        bce_p = F.binary_cross_entropy_with_logits(stage["logit_p"].float(), z_p, reduction="none")
        bce_q = F.binary_cross_entropy_with_logits(stage["logit_q"].float(), z_q, reduction="none")
    else:
        bce_p = F.binary_cross_entropy(stage["c_p"].float().clamp(1e-6, 1 - 1e-6), z_p, reduction="none")
        bce_q = F.binary_cross_entropy(stage["c_q"].float().clamp(1e-6, 1 - 1e-6), z_q, reduction="none")
    terms["conf"] = (_vmean(bce_p, vp) + _vmean(bce_q, vq)).mean()
    kernels = {
        "z_p": z_p, "z_q": z_q,
        "phi_cycl": 0.5 * (_vmean(phi_cycl_p, vp) + _vmean(phi_cycl_q, vq)).detach(),
        "phi_pose": 0.5 * (_vmean(phi_pose_p, vp) + _vmean(phi_pose_q, vq)).detach(),
        "phi_sem": 0.5 * (_vmean(phi_sem_p, vp) + _vmean(phi_sem_q, vq)).detach(),
    }  # fmt: skip
    return terms, kernels


@torch.no_grad()
def _gt_sq_dist(P, Q, vp, vq, gt) -> torch.Tensor:
    """Squared distances ``[B, N, M]`` of the GT-moved query points to the reference points (invalid = big)."""
    R_gt, t_gt = gt
    d2 = pairwise_sq_dist(P @ R_gt.transpose(-1, -2) + t_gt.unsqueeze(1), Q)  # query points in the reference frame
    return d2.masked_fill(~(vp[:, :, None] & vq[:, None, :]), _BIG)  # one pass over [B, N, M]


def _gt_match_loss(stage, P, Q, vp, vq, gt, has_gt, radius: float, d2: torch.Tensor | None = None) -> torch.Tensor:
    """Mean ``-log M[i, j*(i)]`` over points whose GT-transformed position has a neighbour ``j*`` within
    ``radius`` in the other cloud (both directions; rows without GT or without a match are ignored).
    ``d2``: :func:`_gt_sq_dist` when already computed. ``log M`` is the stage's ``log_M_pq`` / ``log_M_qp`` when
    present (the model's, which belong to its ``log_plan``; drop them when replacing ``log_plan``), else derived
    from ``log_plan``."""
    if d2 is None:
        d2 = _gt_sq_dist(P, Q, vp, vq, gt)
    log_M_pq, log_M_qp = stage.get("log_M_pq"), stage.get("log_M_qp")
    if log_M_pq is None or log_M_qp is None:  # argmax / softmax modes (and stage dicts from elsewhere)
        lp = stage["log_plan"].float()
        log_M_pq = lp.log_softmax(-1)
        log_M_qp = lp.transpose(1, 2).log_softmax(-1)
    log_M_pq, log_M_qp = log_M_pq.float(), log_M_qp.float()
    hg = torch.ones(P.shape[0], dtype=torch.bool, device=P.device) if has_gt is None else has_gt
    out = P.sum() * 0
    n = 0
    for log_M, dd, valid in ((log_M_pq, d2, vp), (log_M_qp, d2.transpose(1, 2), vq)):
        dmin, j = dd.min(-1)
        ok = (dmin < radius**2) & valid & hg[:, None]
        if bool(ok.any()):
            nll = -torch.gather(log_M, 2, j.unsqueeze(-1)).squeeze(-1)
            out = out + nll[ok].mean()
            n += 1
    return out / max(n, 1)


def _stego_pair(f1, f2, s1, s2, v1, v2, shift: float) -> torch.Tensor:
    """STEGO correspondence loss for one pair of point sets -> ``[B]``."""
    fd = _cos(f1, f2).detach()  # backbone correlation (frozen)
    pair = (v1[:, :, None] & v2[:, None, :]).to(fd.dtype)
    n2 = pair.sum(-1, keepdim=True).clamp_min(1)
    row_mean = (fd * pair).sum(-1, keepdim=True) / n2
    glob = (fd * pair).sum((-1, -2), keepdim=True) / pair.sum((-1, -2), keepdim=True).clamp_min(1)
    fd = fd - row_mean + glob  # STEGO "pointwise" centring, keeping the global mean
    sd = _cos(s1, s2).clamp(0.0, 0.8)  # STEGO zero-clamp
    loss = -(sd * (fd - shift)) * pair
    return loss.sum((-1, -2)) / pair.sum((-1, -2)).clamp_min(1)


def stego_loss(semantic: Mapping[str, torch.Tensor], conf: Mapping[str, Any], obj_id: torch.Tensor | None = None):
    """STEGO loss on the coarse points (see the module docstring) -> scalar."""
    with torch.autocast(device_type=semantic["S_p"].device.type, enabled=False):
        return _stego_loss(semantic, conf, obj_id)


def _stego_loss(semantic, conf, obj_id):
    sc = conf["stego"]
    S_p, S_q, F_p, F_q = semantic["S_p"], semantic["S_q"], semantic["F_p"], semantic["F_q"]
    vp, vq = semantic["valid_p"], semantic["valid_q"]
    intra = 0.5 * (
        _stego_pair(F_p, F_p, S_p, S_p, vp, vp, sc["pos_intra_shift"])
        + _stego_pair(F_q, F_q, S_q, S_q, vq, vq, sc["pos_intra_shift"])
    )
    inter = 0.5 * (
        _stego_pair(F_p, F_q, S_p, S_q, vp, vq, sc["pos_inter_shift"])
        + _stego_pair(F_q, F_p, S_q, S_p, vq, vp, sc["pos_inter_shift"])
    )
    total = sc["pos_intra_weight"] * intra.mean() + sc["pos_inter_weight"] * inter.mean()
    B = S_p.shape[0]
    if B > 1:
        roll = torch.roll(torch.arange(B, device=S_p.device), 1)
        neg = _stego_pair(F_p, F_q[roll], S_p, S_q[roll], vp, vq[roll], sc["neg_inter_shift"])
        keep = torch.ones(B, dtype=torch.bool, device=S_p.device)
        if obj_id is not None:
            oid = torch.as_tensor(obj_id, device=S_p.device).reshape(B)
            keep = oid != oid[roll]
        if bool(keep.any()):
            total = total + sc["neg_inter_weight"] * neg[keep].mean()
    return total


def compute_losses(
    out: Mapping[str, Any], batch: Mapping[str, Any], conf: Mapping[str, Any] | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total COG loss and a dict of named float terms + diagnostics.

    Args:
        out: :meth:`cogpose.model.COG.forward` output.
        batch: the collated pair batch (``T_q_r`` / ``has_gt`` used for supervision and monitoring).
        conf: loss conf (merged over :data:`default_loss_conf`), or a full model/training conf with a
            ``"loss"`` section.

    Returns:
        ``(total, terms)`` where ``terms`` holds ``loss``, ``{stage}/{cycl,pose,sem,conf}``, ``stego`` and the
        diagnostics ``{stage}/ENT``, ``{stage}/delta_marginal``, ``{stage}/mean_conf``, ``{stage}/phi_*``,
        and, when ``has_gt``, ``{stage}/rot_err_deg`` and ``{stage}/trans_err`` (input units) - monitoring
        only. ``stage`` is ``coarse`` or ``fine`` (fine terms averaged over refinement iterations).
    """
    conf = _resolve_conf(conf)
    coarse = out["coarse"]
    B = coarse["P"].shape[0]
    device = coarse["P"].device
    has_gt = _has_gt(batch, B, device)
    gt = gt_pose_normalized(batch, out["norm"]) if "T_q_r" in batch else None
    gammas = {k: float(conf[f"gamma_{k}"]) for k in ("cycl", "pose", "sem", "conf", "match")}
    total = coarse["P"].new_zeros(())
    logs: dict[str, float] = {}

    groups = [("coarse", [coarse], float(conf["coarse_weight"])), ("fine", list(out["fine"]), float(conf["fine_weight"]))]
    for name, stages, weight in groups:
        if not stages:
            continue
        acc: dict[str, float] = {}
        for st in stages:
            terms, kern = stage_losses(st, conf, gt, has_gt)
            stage_total = sum(gammas[k] * v for k, v in terms.items())
            total = total + weight * stage_total / len(stages)
            with torch.no_grad():
                diag = {f"{k}": float(v) for k, v in terms.items()}
                diag["ENT"] = float(st["ent"].mean()) if "ent" in st else float("nan")
                lp = st["log_plan"].float()
                diag["delta_marginal"] = float(
                    delta_marginal(lp, st.get("ot_w_p", st["w_p"]), st.get("ot_w_q", st["w_q"]), st["valid_p"], st["valid_q"]).mean()
                )
                diag["mean_conf"] = float(
                    0.5 * (_vmean(st["c_p"].float(), st["valid_p"]) + _vmean(st["c_q"].float(), st["valid_q"])).mean()
                )
                diag["mean_label"] = float(
                    0.5 * (_vmean(kern["z_p"], st["valid_p"]) + _vmean(kern["z_q"], st["valid_q"])).mean()
                )
                for k in ("phi_cycl", "phi_pose", "phi_sem"):
                    diag[k] = float(kern[k].mean())
                if gt is not None and bool(has_gt.any()):
                    R_gt_n, t_gt_n = gt
                    rerr = rotation_error_deg(st["R"].float()[has_gt], R_gt_n[has_gt])
                    T = batch["T_q_r"].float()[has_gt]
                    t_gt_mm = -(T[:, :3, :3].transpose(-1, -2) @ T[:, :3, 3:4]).squeeze(-1)
                    terr = (st["t_mm"].float()[has_gt] - t_gt_mm).norm(dim=-1)
                    diag["rot_err_deg"] = float(rerr.mean())
                    diag["trans_err"] = float(terr.mean())
            for k, v in diag.items():
                acc[k] = acc.get(k, 0.0) + v / len(stages)
        for k, v in acc.items():
            logs[f"{name}/{k}"] = v

    sem = out.get("semantic")
    if sem is not None and conf["use_stego"]:
        ls = stego_loss(sem, conf, batch.get("obj_id"))
        total = total + float(conf["gamma_stego"]) * ls
        logs["stego"] = float(ls.detach())
    logs["loss"] = float(total.detach())
    return total, logs
