import pytest
import torch

from cogpose.geometry.alignment import joint_umeyama, weighted_umeyama
from cogpose.geometry.transforms import random_rotation, rotation_error_deg, transform_points


def _problem(B=4, N=100, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(B, generator=g, dtype=dtype)
    t = torch.randn(B, 3, generator=g, dtype=dtype) * 10
    X = torch.randn(B, N, 3, generator=g, dtype=dtype)
    return R, t, X, transform_points(R, t, X)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_random_rigid_transform(dtype):
    R, t, X, Y = _problem(dtype=dtype)
    a = weighted_umeyama(X, Y)
    tol = 1e-5 if dtype == torch.float64 else 1e-4
    assert (a.R - R).abs().max() < tol and (a.t - t).abs().max() < tol * 10
    assert torch.allclose(torch.det(a.R), torch.ones(4, dtype=dtype), atol=1e-5)


def test_noiseless_float64_below_1e5():
    R, t, X, Y = _problem()
    a = weighted_umeyama(X, Y)
    assert (a.R - R).abs().max() < 1e-5 and (a.t - t).abs().max() < 1e-5


def test_gross_outliers_with_zero_weight():
    R, t, X, Y = _problem(N=200, seed=1)
    g = torch.Generator().manual_seed(9)
    out = torch.rand(4, 200, generator=g) < 0.5
    Y = torch.where(out[..., None], torch.randn(Y.shape, generator=g, dtype=Y.dtype) * 100, Y)
    w = (~out).to(Y.dtype)
    a = weighted_umeyama(X, Y, w)
    assert (a.R - R).abs().max() < 1e-6 and (a.t - t).abs().max() < 1e-6
    # without weights it fails, so the test is meaningful
    assert rotation_error_deg(weighted_umeyama(X, Y).R, R).max() > 1.0


def test_reflection_is_never_returned():
    g = torch.Generator().manual_seed(3)
    X = torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    Y = X * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    a = weighted_umeyama(X, Y)
    assert torch.det(a.R).item() == pytest.approx(1.0)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(4)
    X = torch.randn(2, 8, 3, generator=g, dtype=torch.float64, requires_grad=True)
    Y = torch.randn(2, 8, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.rand(2, 8, generator=g, dtype=torch.float64).add(0.1).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, c: weighted_umeyama(a, b, c), (X, Y, w))


def test_gradients_finite_for_equal_singular_values():
    # a symmetric configuration: the covariance of a regular octahedron has 3 equal singular values
    X = torch.tensor(
        [[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=torch.float64
    )[None].requires_grad_()
    a = weighted_umeyama(X, X.detach().clone())
    (a.R.sum() + a.t.sum()).backward()
    assert torch.isfinite(X.grad).all()
    assert torch.allclose(a.R, torch.eye(3, dtype=torch.float64)[None], atol=1e-10)


@pytest.mark.parametrize(
    "X,w",
    [
        (torch.ones(1, 10, 3), None),  # all points equal
        (torch.linspace(0, 1, 10)[None, :, None].repeat(1, 1, 3), None),  # collinear
        (torch.randn(1, 1, 3), None),  # one point
        (torch.randn(1, 10, 3), torch.zeros(1, 10)),  # all-zero weights -> uniform fallback
    ],
)
def test_degenerate_inputs_never_nan(X, w):
    X = X.clone().requires_grad_()
    Y = X.detach() + 1.0
    a = weighted_umeyama(X, Y, w)
    (a.R.sum() + a.t.sum()).backward()
    assert torch.isfinite(a.R).all() and torch.isfinite(a.t).all() and torch.isfinite(X.grad).all()
    assert torch.allclose(torch.det(a.R), torch.ones(1), atol=1e-5)
    # the weighted centroids are always aligned
    mx, my = X.detach().mean(1), Y.mean(1)
    assert torch.allclose((a.R @ mx[..., None])[..., 0] + a.t, my, atol=1e-4)


def test_joint_umeyama_with_perfect_correspondences():
    g = torch.Generator().manual_seed(6)
    R, t, P, Q = _problem(B=2, N=30, seed=6)
    perm = torch.randperm(30, generator=g)
    Qp = Q[:, perm]
    M_pq = torch.zeros(2, 30, 30, dtype=torch.float64)
    M_pq[:, torch.arange(30), torch.argsort(perm)] = 1.0  # P[i] -> Qp[inv_perm[i]] = Q[i]
    M_qp = M_pq.transpose(1, 2).clone()
    w = torch.ones(2, 30, dtype=torch.float64)
    a = joint_umeyama(P, Qp, M_pq, M_qp, w, w)
    assert (a.R - R).abs().max() < 1e-8 and (a.t - t).abs().max() < 1e-8


def test_input_validation():
    with pytest.raises(ValueError, match="weights"):
        weighted_umeyama(torch.zeros(1, 4, 3), torch.zeros(1, 4, 3), torch.zeros(1, 5))
    with pytest.raises(ValueError, match=r"\[B, N, 3\]"):
        weighted_umeyama(torch.zeros(1, 4, 3), torch.zeros(1, 5, 3))


def _diffuse_plans(P, Q, wrong: float, seed: int):
    """Plans ``M_pq``, ``M_qp`` ``[B, N, N]`` between ``P`` and ``Q = R P + t`` (same order): each row has its
    mass on the right partner, except a share ``wrong`` of the rows, whose largest entry is a random wrong point;
    every row also spreads 30 % of its mass over the whole cloud (a diffuse plan)."""
    g = torch.Generator().manual_seed(seed)
    B, N, _ = P.shape
    M = torch.full((B, N, N), 0.3 / N, dtype=P.dtype)
    j = torch.arange(N).repeat(B, 1)
    bad = torch.rand(B, N, generator=g) < wrong
    j = torch.where(bad, torch.randint(0, N, (B, N), generator=g), j)
    M.scatter_add_(2, j[..., None], torch.full((B, N, 1), 0.7, dtype=P.dtype))
    return M, M.transpose(1, 2).contiguous() / M.transpose(1, 2).sum(-1, keepdim=True)


def test_robust_plan_umeyama_exact_with_right_matches_and_robust_to_wrong_ones():
    """Hard matches of plans with the right partners on top recover the pose exactly, diffuse as the plans are
    (the soft mean of a diffuse row is pulled to the centroid); with 40 % of the rows' tops wrong the
    reweighted solve stays within a degree, where the paper's soft solve and the unweighted hard one do not."""
    from cogpose.geometry.alignment import robust_plan_umeyama

    R, t, P, Q = _problem(B=3, N=200, seed=2)
    w = torch.full((3, 200), 1.0 / 200, dtype=torch.float64)
    M_pq, M_qp = _diffuse_plans(P, Q, 0.0, 0)
    a = robust_plan_umeyama(P, Q, M_pq, M_qp, w, w, sigma=0.1, iters=0)
    assert (a.R - R).abs().max() < 1e-8 and (a.t - t).abs().max() < 1e-7
    M_pq, M_qp = _diffuse_plans(P, Q, 0.4, 1)
    robust = robust_plan_umeyama(P, Q, M_pq, M_qp, w, w, sigma=0.1, iters=10)
    hard = robust_plan_umeyama(P, Q, M_pq, M_qp, w, w, sigma=0.1, iters=0)
    soft = joint_umeyama(P, Q, M_pq, M_qp, w, w)
    err = lambda a: rotation_error_deg(a.R, R)  # noqa: E731
    assert err(robust).max() < 1.0, err(robust)
    assert (err(hard) > 3 * err(robust)).all() and (err(soft) > 3 * err(robust)).all(), (err(hard), err(soft))


def test_robust_plan_umeyama_validates_and_keeps_a_pose_when_every_weight_vanishes():
    from cogpose.geometry.alignment import robust_plan_umeyama

    R, t, P, Q = _problem(B=2, N=20, seed=3)
    M = torch.eye(20, dtype=torch.float64).repeat(2, 1, 1)
    w = torch.ones(2, 20, dtype=torch.float64)
    with pytest.raises(ValueError, match="do not agree"):
        robust_plan_umeyama(P, Q[:, :10], M, M, w, w, sigma=0.1)
    with pytest.raises(ValueError, match="w_p"):
        robust_plan_umeyama(P, Q, M, M, w[:, :5], w, sigma=0.1)
    with pytest.raises(ValueError, match="sigma"):
        robust_plan_umeyama(P, Q, M, M, w, w, sigma=0.0)
    far = robust_plan_umeyama(P, Q + 1e6 * (torch.arange(20.0, dtype=torch.float64)[:, None] % 2), M, M, w, w,
                              sigma=1e-9, iters=3)  # every residual huge: the first solve is kept
    assert torch.isfinite(far.R).all() and torch.allclose(torch.det(far.R), torch.ones(2, dtype=torch.float64))
