import numpy as np
import pytest
import torch

from cogpose.geometry.transforms import (
    apply_transform,
    axis_angle_to_matrix,
    column_to_paper,
    compose,
    invert,
    make_transform,
    orthonormalize,
    paper_to_column,
    random_rotation,
    rotation_error_deg,
    rotation_grid,
    split_transform,
    transform_points,
    translation_error,
)


def _rand_T(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return make_transform(random_rotation(n, generator=g, dtype=dtype), torch.randn(n, 3, generator=g, dtype=dtype) * 100)


def test_convention_x_cam_equals_R_x_plus_t():
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64))
    t = torch.tensor([10.0, 0.0, 500.0], dtype=torch.float64)
    x_model = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    x_cam = transform_points(R, t, x_model)
    # +x rotated by +90 deg about z is +y, then translated
    assert torch.allclose(x_cam, torch.tensor([[10.0, 1.0, 500.0]], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(apply_transform(make_transform(R, t), x_model), x_cam)


def test_random_rotations_are_rotations_and_uniform():
    R = random_rotation(4000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(4000, dtype=torch.float64), atol=1e-12)
    # uniform on SO(3): the angle density is (1 - cos a) / pi, mean angle = pi/2 + 2/pi
    ang = torch.deg2rad(rotation_error_deg(eye.expand_as(R), R))
    assert abs(ang.mean().item() - (np.pi / 2 + 2 / np.pi)) < 0.05
    # the rotated x axis is isotropic
    assert R[:, :, 0].mean(0).abs().max() < 0.05


def _nearest_angle(R: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """Angle (deg) from each of ``R [n, 3, 3]`` to its nearest rotation of ``G [m, 3, 3]``."""
    n, m = len(R), len(G)
    e = rotation_error_deg(R[:, None].expand(n, m, 3, 3).reshape(-1, 3, 3),
                           G[None].expand(n, m, 3, 3).reshape(-1, 3, 3))
    return e.view(n, m).min(1).values


def test_rotation_grid_covers_so3_better_than_random_draws():
    G = rotation_grid(128, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(G @ G.transpose(-1, -2), eye.expand_as(G), atol=1e-12)
    assert torch.allclose(torch.det(G), torch.ones(128, dtype=torch.float64), atol=1e-12)
    assert torch.equal(G, rotation_grid(128, dtype=torch.float64))  # deterministic
    probes = random_rotation(1000, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    worst_grid = _nearest_angle(probes, G).max()
    rand = random_rotation(128, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    worst_rand = _nearest_angle(probes, rand).max()
    # a low-discrepancy cover: its largest gap is well below that of as many random rotations
    assert worst_grid < 0.85 * worst_rand
    assert worst_grid < 60.0
    with pytest.raises(ValueError, match="n: expected"):
        rotation_grid(0)


def test_compose_invert_apply_batched():
    T1, T2 = _rand_T(7, 0), _rand_T(7, 1)
    x = torch.randn(7, 20, 3, dtype=torch.float64)
    assert torch.allclose(apply_transform(compose(T1, T2), x), apply_transform(T1, apply_transform(T2, x)), atol=1e-9)
    eye = torch.eye(4, dtype=torch.float64).expand(7, 4, 4)
    assert torch.allclose(compose(T1, invert(T1)), eye, atol=1e-10)
    assert torch.allclose(compose(invert(T1), T1), eye, atol=1e-10)
    R, t = split_transform(T1)
    assert torch.allclose(make_transform(R, t), T1)


def test_numpy_in_numpy_out():
    T = _rand_T(3).numpy()
    Ti = invert(T)
    assert isinstance(Ti, np.ndarray)
    np.testing.assert_allclose(T @ Ti, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-10)


def test_rotation_and_translation_errors():
    R = random_rotation(5, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    for deg in (0.0, 1e-3, 5.0, 90.0, 179.0, 180.0):
        d = axis_angle_to_matrix(torch.tensor([0.0, np.deg2rad(deg), 0.0], dtype=torch.float64))
        err = rotation_error_deg(R, R @ d)
        assert torch.allclose(err, torch.full((5,), deg, dtype=torch.float64), atol=1e-6), (deg, err)
    t = torch.tensor([[0.0, 3.0, 4.0]])
    assert translation_error(t, torch.zeros(1, 3)).item() == pytest.approx(5.0)


def test_orthonormalize_fixes_noise_and_reflection():
    R = random_rotation(4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    Rn = orthonormalize(R + 1e-3 * torch.randn(4, 3, 3, dtype=torch.float64))
    assert torch.allclose(torch.det(Rn), torch.ones(4, dtype=torch.float64), atol=1e-12)
    assert rotation_error_deg(R, Rn).max() < 0.5


def test_paper_row_vector_mapping():
    """Paper: Q = P R_pq + 1 t_pq^T (rows, query -> reference). Package: q = R_r_q p + t_r_q."""
    g = torch.Generator().manual_seed(5)
    R_pq = random_rotation(1, generator=g, dtype=torch.float64)[0]
    t_pq = torch.randn(3, generator=g, dtype=torch.float64)
    P = torch.randn(50, 3, generator=g, dtype=torch.float64)
    Q_paper = P @ R_pq + t_pq[None]
    R_rq, t_rq = paper_to_column(R_pq, t_pq)
    assert torch.allclose(transform_points(R_rq, t_rq, P), Q_paper, atol=1e-12)
    R_back, t_back = column_to_paper(R_rq, t_rq)
    assert torch.allclose(R_back, R_pq) and torch.allclose(t_back, t_pq)
    # the user-facing pose is reference -> query: its inverse maps Q back onto P
    T_q_r = invert(make_transform(R_rq, t_rq))
    assert torch.allclose(apply_transform(T_q_r, Q_paper), P, atol=1e-10)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\]"):
        make_transform(torch.zeros(2, 3), torch.zeros(3))
    with pytest.raises(ValueError, match="4, 4"):
        invert(torch.zeros(3, 3))


def test_rotation_angle_one_formula_matches_arccos_to_rounding():
    """rotation_angle_deg (atan2 of sine and cosine) equals the textbook arccos formula to rounding away from 0
    and 180 deg, and stays accurate at them; pose_errors / invert_rt are its batched users."""
    from cogpose.geometry.transforms import (invert, invert_rt, make_transform, pose_errors, random_rotation,
                                             rotation_angle_deg)  # fmt: skip

    g = torch.Generator().manual_seed(0)
    R = random_rotation(64, generator=g, dtype=torch.float64)
    arccos = torch.rad2deg(torch.arccos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    ang = rotation_angle_deg(R)
    mid = (arccos > 1.0) & (arccos < 179.0)
    assert torch.allclose(ang[mid], arccos[mid], atol=1e-9)
    small = torch.tensor([[1.0, -1e-7, 0.0], [1e-7, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert abs(float(rotation_angle_deg(small)) - float(np.degrees(1e-7))) < 1e-12  # arccos gives 0 here
    t = torch.randn(64, 3, generator=g, dtype=torch.float64) * 100
    T = make_transform(R, t)
    rot, trans = pose_errors(T, T)
    assert float(rot.max()) < 1e-5 and float(trans.max()) < 1e-9 and rot.shape == (64,)
    Ri, ti = invert_rt(R, t)
    assert torch.allclose(make_transform(Ri, ti), invert(T)) and torch.allclose(T @ invert(T), torch.eye(4, dtype=T.dtype))
    rot_np, _ = pose_errors(T[0].numpy(), invert(T[0]).numpy())
    assert isinstance(rot_np, np.ndarray) and np.isclose(rot_np, float(rotation_angle_deg(R[0] @ R[0])))
