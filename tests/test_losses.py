"""COG losses: values, gradient routing (which parameters each term reaches), detached labels, diagnostics."""

from __future__ import annotations

import math

import pytest
import torch

from cogpose.geometry.pointcloud import farthest_point_sample
from cogpose.geometry.transforms import random_rotation
from cogpose.losses import compute_losses, default_loss_conf, stage_losses, stego_loss
from cogpose.model import COG

pytestmark = pytest.mark.usefixtures("one_thread")


from tiny_model import TINY  # noqa: E402  (shared tiny conf)


def make_batch(B=2, N=64, n=16, d_f=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    P = torch.randn(B, N, 3, generator=g) * torch.tensor([50.0, 30.0, 20.0]) + torch.tensor([0, 0, 500.0])
    R = random_rotation(B, generator=g)
    t = torch.randn(B, 3, generator=g) * 20
    # the reference: the same object rigidly moved, re-ordered and with 3 mm noise (an exact copy would be
    # matched perfectly by the rigid-invariant coarse features even untrained, saturating every kernel)
    perm = torch.randperm(N, generator=g)
    Q = (P[:, perm] + 3.0 * torch.randn(B, N, 3, generator=g)) @ R.transpose(-1, -2) + t[:, None]
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, :3, :3] = R.transpose(-1, -2)
    T[:, :3, 3] = -(R.transpose(-1, -2) @ t[..., None]).squeeze(-1)
    F = torch.randn(B, N, d_f, generator=g)
    F_r = F[:, perm] + 0.1 * torch.randn(B, N, d_f, generator=g)
    return {
        "q_points": P, "r_points": Q,
        "q_valid": torch.ones(B, N, dtype=torch.bool), "r_valid": torch.ones(B, N, dtype=torch.bool),
        "q_coarse_idx": farthest_point_sample(P, n), "r_coarse_idx": farthest_point_sample(Q, n),
        "q_feats": F, "r_feats": F_r,
        "T_q_r": T, "has_gt": torch.ones(B, dtype=torch.bool), "obj_id": torch.arange(B),
    }  # fmt: skip


def _single_term_conf(term: str) -> dict:
    conf = {f"gamma_{k}": 0.0 for k in ("cycl", "pose", "sem", "conf", "stego")}
    conf[f"gamma_{term}"] = 1.0
    return conf


def _grad_norms(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    out = {}
    for name, p in model.named_parameters():
        out[name] = None if p.grad is None else float(p.grad.norm())
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), name
    return out


def _reaches(grads, prefix):
    return any(v is not None and v > 0 for k, v in grads.items() if k.startswith(prefix))


@pytest.mark.parametrize("term", ["cycl", "pose", "sem", "conf", "stego"])
def test_each_term_reaches_the_right_parameters(term):
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    out = m(b)
    loss, terms = compute_losses(out, b, _single_term_conf(term))
    assert torch.isfinite(loss) and loss.requires_grad
    g = _grad_norms(m, loss)
    if term == "stego":
        # STEGO trains the semantic head only
        assert _reaches(g, "semantic_head.")
        assert not _reaches(g, "coarse.") and not _reaches(g, "fine.")
        return
    # S is detached outside the STEGO loss (semantic.detach = True)
    assert not _reaches(g, "semantic_head."), term
    assert _reaches(g, "coarse.conf_head.") or term != "conf"
    for phase in ("coarse.", "fine."):
        assert _reaches(g, phase + "self_layers."), (term, phase)
        assert _reaches(g, phase + "feat_in."), (term, phase)
    if term == "conf":
        # BCE(c, detach(z)) reaches the confidence head, never the matching projection G
        assert _reaches(g, "coarse.conf_head.") and _reaches(g, "fine.conf_head.")
        assert not _reaches(g, "coarse.out_proj.") and not _reaches(g, "fine.out_proj.")
    else:
        assert _reaches(g, "coarse.out_proj.") and _reaches(g, "fine.out_proj.")


def test_pseudo_labels_are_detached_and_in_range():
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    out = m(b)
    terms, kern = stage_losses(out["fine"][0], default_loss_conf)
    for z in (kern["z_p"], kern["z_q"]):
        assert not z.requires_grad
        assert torch.all((z >= 0) & (z <= 1))
    assert all(v.requires_grad for v in terms.values())


def test_weights_detach_switch():
    # uniform OT: the matches do not depend on c, so c is reached only through the loss weights w = c / mean(c)
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6, "matching": {"mode": "uniform_ot"}})
    b = make_batch()
    out = m(b)
    conf = {**_single_term_conf("cycl"), "detach_weights": True}
    loss, _ = compute_losses(out, b, conf)
    g = _grad_norms(m, loss)
    assert not _reaches(g, "coarse.conf_head.")  # w = c / mean(c) detached -> no gradient into c
    out = m(b)
    loss, _ = compute_losses(out, b, _single_term_conf("cycl"))
    g = _grad_norms(m, loss)
    assert _reaches(g, "coarse.conf_head.")


def test_pose_terms_vanish_at_the_gt_pose():
    """With a perfect pose the supervised pose loss is 0 and the unsupervised one is at its minimum."""
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch(B=1, N=64)
    T = b["T_q_r"][0]  # make the reference an exact rigid copy of the query (x_r = R_rq x_q + t_rq)
    R_rq = T[:3, :3].T
    b["r_points"] = b["q_points"] @ R_rq.T + (-R_rq @ T[:3, 3])
    out = m(b)
    from cogpose.losses import gt_pose_normalized

    R_gt, t_gt = gt_pose_normalized(b, out["norm"])
    st = dict(out["fine"][0], R=R_gt, t=t_gt)
    sup, _ = stage_losses(st, {**default_loss_conf, "supervised": True}, (R_gt, t_gt), torch.tensor([True]))
    assert float(sup["pose"].detach()) < 1e-6
    unsup_gt, _ = stage_losses(st, default_loss_conf)
    assert float(unsup_gt["pose"]) < 1e-4  # the reference is an exact rigid copy: Chamfer distance 0
    R_bad = random_rotation(1, generator=torch.Generator().manual_seed(3))
    unsup_bad, _ = stage_losses(dict(st, R=R_bad), default_loss_conf)
    sup_bad, _ = stage_losses(dict(st, R=R_bad), {**default_loss_conf, "supervised": True}, (R_gt, t_gt))
    assert float(unsup_bad["pose"]) > 10 * float(unsup_gt["pose"]) + 1e-3
    assert float(sup_bad["pose"]) > 1e-3


def test_cycle_term_is_zero_for_permutation_matches():
    """A one-to-one (permutation) correspondence reconstructs every point exactly."""
    B, N = 1, 10
    P = torch.randn(B, N, 3)
    perm = torch.randperm(N)
    Q = P[:, perm]
    M_pq = torch.zeros(B, N, N)
    M_pq[0, perm, torch.arange(N)] = 1.0  # P_i -> Q_j where perm[j] = i
    st = {
        "P": P, "Q": Q, "R": torch.eye(3)[None], "t": torch.zeros(1, 3),
        "valid_p": torch.ones(B, N, dtype=torch.bool), "valid_q": torch.ones(B, N, dtype=torch.bool),
        "M_pq": M_pq, "M_qp": M_pq.transpose(1, 2), "w_p": torch.ones(B, N), "w_q": torch.ones(B, N),
        "c_p": torch.full((B, N), 0.5), "c_q": torch.full((B, N), 0.5),
    }  # fmt: skip
    terms, kern = stage_losses(st, default_loss_conf)
    assert float(terms["cycl"]) < 1e-6 and float(terms["pose"]) < 1e-6
    assert torch.allclose(kern["z_p"], torch.ones(B, N), atol=1e-5)
    # uniform (blurred) matches do not reconstruct
    st_u = dict(st, M_pq=torch.full((B, N, N), 1.0 / N), M_qp=torch.full((B, N, N), 1.0 / N))
    terms_u, _ = stage_losses(st_u, default_loss_conf)
    assert float(terms_u["cycl"]) > 0.1


def test_ablation_switches_zero_the_terms():
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    out = m(b)
    _, t_on = compute_losses(out, b)
    _, t_off = compute_losses(out, b, {"use_cycl": False, "use_sem": False, "use_stego": False})
    assert t_on["coarse/cycl"] > 0 and t_on["fine/sem"] > 0 and "stego" in t_on
    assert t_off["coarse/cycl"] == 0 and t_off["fine/sem"] == 0 and "stego" not in t_off
    assert t_off["loss"] < t_on["loss"]


def test_compute_losses_reports_diagnostics():
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    out = m(b)
    total, terms = compute_losses(out, b, {"loss": {"supervised": True}})  # a full conf with a loss section
    for stage in ("coarse", "fine"):
        for k in ("cycl", "pose", "sem", "conf", "ENT", "delta_marginal", "mean_conf", "rot_err_deg", "trans_err"):
            assert f"{stage}/{k}" in terms, (stage, k)
            assert math.isfinite(terms[f"{stage}/{k}"])
        assert 1.0 <= terms[f"{stage}/ENT"] <= 64
        assert 0 <= terms[f"{stage}/rot_err_deg"] <= 180
    assert terms["loss"] == pytest.approx(float(total), rel=1e-5)
    b2 = dict(b, has_gt=torch.zeros(2, dtype=torch.bool))
    _, terms2 = compute_losses(m(b2), b2)
    assert "coarse/rot_err_deg" not in terms2


def test_stego_loss_prefers_features_that_follow_the_backbone():
    """Head outputs correlated like the backbone features score lower than anti-correlated ones."""
    g = torch.Generator().manual_seed(0)
    B, N, d = 2, 32, 8
    F_p = torch.randn(B, N, d, generator=g)
    F_q = F_p + 0.05 * torch.randn(B, N, d, generator=g)
    v = torch.ones(B, N, dtype=torch.bool)
    good = {"S_p": F_p, "S_q": F_q, "F_p": F_p, "F_q": F_q, "valid_p": v, "valid_q": v}
    bad = dict(good, S_p=torch.randn(B, N, d, generator=g), S_q=torch.randn(B, N, d, generator=g))
    lg = stego_loss(good, default_loss_conf, torch.arange(B))
    lb = stego_loss(bad, default_loss_conf, torch.arange(B))
    assert float(lg) < float(lb)


def test_gt_match_loss_is_off_by_default_and_trains_the_matching():
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    out = m(b)
    _, terms = compute_losses(out, b, {})
    assert "coarse/match" not in terms  # the paper's recipes do not use it
    conf = {**_single_term_conf("cycl"), "gamma_cycl": 0.0, "gamma_match": 1.0, "match_radius": 0.05}
    loss, terms = compute_losses(out, b, conf)
    assert terms["coarse/match"] > 0 and math.isfinite(terms["fine/match"])
    g = _grad_norms(m, loss)
    assert _reaches(g, "coarse.out_proj.") and _reaches(g, "fine.out_proj.")
    # (it also reaches the confidence heads: with confidence-marginal OT the plan depends on c / mean(c))
    # the loss is small for a plan concentrated on the GT neighbours and large for a uniform one
    st = dict(out["coarse"])
    from cogpose.losses import _gt_match_loss, gt_pose_normalized

    gt = gt_pose_normalized(b, out["norm"])
    P, Q = st["P"].float(), st["Q"].float()
    P_gt = P @ gt[0].transpose(-1, -2) + gt[1].unsqueeze(1)
    j = torch.cdist(P_gt, Q).argmin(-1)
    good = torch.full(st["log_plan"].shape, -30.0)
    good.scatter_(2, j.unsqueeze(-1), 0.0)
    # a replaced plan: drop the model's cached log M (the loss then derives them from log_plan)
    st_good = {**st, "log_plan": good, "log_M_pq": None, "log_M_qp": None}
    st_uniform = {**st, "log_plan": torch.zeros_like(good), "log_M_pq": None, "log_M_qp": None}
    lg = _gt_match_loss(st_good, P, Q, st["valid_p"], st["valid_q"], gt, None, 0.05)
    lu = _gt_match_loss(st_uniform, P, Q, st["valid_p"], st["valid_q"], gt, None, 0.05)
    assert lu > math.log(P.shape[1]) * 0.9 and lg < lu / 2


def test_gt_overlap_confidence_labels():
    """loss.conf_label=gt_overlap: the BCE targets are 1 exactly where the GT-moved point has a partner."""
    torch.manual_seed(0)
    m = COG({**TINY, "feat_dim": 6})
    b = make_batch()
    # cut the reference in half: query points whose GT partner is gone must get label 0
    keep = b["r_points"][..., 0] > b["r_points"][..., 0].median(dim=1, keepdim=True).values
    b["r_valid"] = keep
    out = m(b)
    from cogpose.losses import gt_pose_normalized

    gt = gt_pose_normalized(b, out["norm"])
    st = out["fine"][0]
    conf = {**default_loss_conf, "supervised": True, "conf_label": "gt_overlap", "match_radius": 0.02}
    _, kern = stage_losses(st, conf, gt, b["has_gt"])
    P_gt = st["P"] @ gt[0].transpose(-1, -2) + gt[1].unsqueeze(1)
    d = torch.cdist(P_gt, st["Q"]).masked_fill(~st["valid_q"][:, None, :], 1e9).min(-1).values
    assert torch.equal(kern["z_p"], (d < 0.02).float())
    assert 0.1 < float(kern["z_p"].mean()) < 0.9  # both labels occur
    _, kern_pseudo = stage_losses(st, {**conf, "conf_label": "pseudo"}, gt, b["has_gt"])
    assert not torch.equal(kern_pseudo["z_p"], kern["z_p"])
    with pytest.raises(ValueError, match="conf_label"):
        stage_losses(st, {**conf, "conf_label": "oracle"}, gt, b["has_gt"])
