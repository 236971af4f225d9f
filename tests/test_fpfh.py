"""FPFH descriptors in torch (cogpose.geometry.fpfh) and the estimator's geometric hypotheses built on them."""

from __future__ import annotations

import math

import pytest
import torch

from cogpose.geometry.fpfh import fpfh, mutual_matches
from cogpose.geometry.icp import estimate_normals
from cogpose.geometry.transforms import axis_angle_to_matrix
from cogpose.matching.hypotheses import sample_hypotheses

pytestmark = pytest.mark.usefixtures("one_thread")


def _blob(n: int = 700, seed: int = 0) -> torch.Tensor:
    """Points on a bumpy, non-symmetric closed surface (mm), 400 mm in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    r = 40 + 8 * torch.sin(3 * d[:, 0]) * torch.cos(2 * d[:, 1]) + 5 * d[:, 2] ** 3 + 4 * d[:, 0] * d[:, 1]
    return d * r[:, None] * torch.tensor([1.0, 0.8, 0.6]) + torch.tensor([0.0, 0.0, 400.0])


def _rot(deg: float, axis=(0.2, 0.9, -0.4)) -> torch.Tensor:
    a = torch.tensor(axis)
    return axis_angle_to_matrix(a / a.norm() * math.radians(deg))


def _outward_normals(P: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """PCA normals of a closed blob oriented away from its centre (the camera-facing rule of
    estimate_normals is for single views; this cloud is the whole surface)."""
    n = estimate_normals(P[None])[0]
    return torch.where(((P - centre) * n).sum(-1, keepdim=True) < 0, -n, n)


def test_fpfh_is_rigid_invariant_and_shaped():
    P = _blob()
    R, t = _rot(70.0), torch.tensor([5.0, -8.0, 30.0])
    c = P.mean(0)
    P2 = P @ R.T + t
    F1 = fpfh(P[None], _outward_normals(P, c)[None], 12.0)[0]
    F2 = fpfh(P2[None], _outward_normals(P2, c @ R.T + t)[None], 12.0)[0]
    assert F1.shape == (700, 33) and torch.isfinite(F1).all()
    # each sub-histogram holds 100 (own SPFH) + 100 (neighbours') for a point with neighbours
    has = F1.abs().sum(-1) > 0
    assert has.float().mean() > 0.95
    assert torch.allclose(F1[has].reshape(-1, 3, 11).sum(-1), torch.full((int(has.sum()), 3), 200.0), atol=1e-3)
    # the same surface moved rigidly gives the same descriptors, up to a neighbour that lands on a bin edge or
    # the radius edge in float32 (one such neighbour moves ~2 x 100 / 32 of the 600 total)
    close = (F1 - F2).abs().sum(-1) < 20.0
    assert close.float().mean() > 0.95
    # and they discriminate: a point's nearest descriptor on the moved copy is mostly itself
    idx, mutual = mutual_matches(F1[None], F2[None], torch.ones(1, 700, dtype=torch.bool),
                                 torch.ones(1, 700, dtype=torch.bool))  # fmt: skip
    right = idx[0] == torch.arange(700)
    assert right.float().mean() > 0.3 and (right & mutual[0]).sum() > 100


def test_fpfh_masks_invalid_points_and_checks_shapes():
    P = _blob(300)
    valid = torch.ones(1, 300, dtype=torch.bool)
    valid[0, :50] = False
    P_bad = P.clone()
    P_bad[:50] = 1e6  # garbage where invalid: must not leak into valid points' features
    n = _outward_normals(P, P.mean(0))[None]
    F = fpfh(P_bad[None], n, 15.0, valid)
    F_ref = fpfh(P[50:][None], n[:, 50:], 15.0)
    assert (F[0, :50] == 0).all()
    assert torch.allclose(F[0, 50:], F_ref[0], atol=1e-3)
    with pytest.raises(ValueError, match="fpfh"):
        fpfh(P, n[0], 15.0)


def test_mutual_matches_ignore_invalid_rows():
    F = torch.eye(5)[None]
    vp = torch.tensor([[True, True, False, True, True]])
    vq = torch.tensor([[True, True, True, True, False]])
    idx, mutual = mutual_matches(F, F, vp, vq)
    assert idx[0, [0, 1, 3]].tolist() == [0, 1, 3]  # row 4's own partner is invalid: it matches another
    assert mutual[0].tolist() == [True, True, False, True, False]


def test_fpfh_matches_give_the_pose_at_a_wide_rotation():
    """Two samples of the same blob 150 deg apart: RANSAC over mutual FPFH matches finds the pose (the case
    where the learned plan has too few right matches)."""
    P = _blob(900, seed=1)
    Q0 = _blob(900, seed=2)  # another sample of the same surface
    R, t = _rot(150.0), torch.tensor([10.0, 0.0, 20.0])
    Q = Q0 @ R.T + t
    r = 14.0
    Fp = fpfh(P[None], _outward_normals(P, P.mean(0))[None], r)
    Fq = fpfh(Q[None], _outward_normals(Q, Q.mean(0))[None], r)
    ones = torch.ones(1, 900, dtype=torch.bool)
    idx, mutual = mutual_matches(Fp, Fq, ones, ones)
    size = torch.tensor([2 * (Q - Q.mean(0)).norm(dim=-1).max()])
    Rh, th, _ = sample_hypotheses(P[None], Q[None], idx, mutual.float(), 256, size,
                                  generator=torch.Generator().manual_seed(0))  # fmt: skip
    err = torch.rad2deg(torch.arccos((((Rh[0] @ R.T).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert float(err.min()) < 10.0
