r"""The one pose convention of cogpose.

.. math::

    x_{cam} = R\,x_{model} + t \qquad \text{(column vectors)}

A pose is a rotation ``R [..., 3, 3]`` and translation ``t [..., 3]``, or the homogeneous matrix
``T [..., 4, 4] = [[R, t], [0, 1]]``. ``T_a_b`` maps coordinates in frame *b* to frame *a*, so poses chain as
``T_a_c = compose(T_a_b, T_b_c)``. Translations are in millimetres at every BOP / file boundary (inside the
network coordinates are normalised, see :mod:`cogpose.model`).

**Mapping from the paper.** The paper writes row vectors and estimates the transform from the query cloud P to
the reference cloud Q: :math:`Q = P R_{pq} + \mathbf{1} t_{pq}^\top`. Transposing one row,
:math:`q = R_{pq}^\top p + t_{pq}`, so in our convention the query->reference transform is
``R_r_q = R_pq.T`` and ``t_r_q = t_pq`` (:func:`paper_to_column`). The pose cogpose returns to users is
the *reference camera -> query camera* transform ``T_q_r = invert(T_r_q)``; the object pose in the query camera
is then ``T_q_model = compose(T_q_r, T_r_model)``.

Every function accepts torch tensors (any batch shape, device and dtype are taken from the input) or numpy
arrays (numpy in -> numpy out).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cogpose.geometry._compat import numpy_compatible

__all__ = [
    "make_transform",
    "split_transform",
    "compose",
    "invert",
    "invert_rt",
    "apply_transform",
    "transform_points",
    "random_rotation",
    "rotation_grid",
    "rotation_angle_deg",
    "rotation_error_deg",
    "camera_roll",
    "pose_errors",
    "translation_error",
    "orthonormalize",
    "axis_angle_to_matrix",
    "paper_to_column",
    "column_to_paper",
]


def _check_rt(R: torch.Tensor, t: torch.Tensor) -> None:
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape [..., 3, 3], got {tuple(R.shape)}")
    if t.shape[-1] != 3:
        raise ValueError(f"t must have shape [..., 3], got {tuple(t.shape)}")


def _check_T(T: torch.Tensor) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape [..., 4, 4], got {tuple(T.shape)}")


@numpy_compatible
def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R [..., 3, 3]``, ``t [..., 3]`` -> ``T [..., 4, 4]``."""
    _check_rt(R, t)
    # numpy's broadcast_shapes: torch's imports torch.fx's symbolic shapes on first use (~1 s at a cold start)
    batch = np.broadcast_shapes(tuple(R.shape[:-2]), tuple(t.shape[:-1]))
    T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t.to(R.dtype)
    T[..., 3, 3] = 1
    return T


@numpy_compatible
def split_transform(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``T [..., 4, 4]`` -> ``(R [..., 3, 3], t [..., 3])``."""
    _check_T(T)
    return T[..., :3, :3], T[..., :3, 3]


@numpy_compatible
def compose(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """``T_a_c = T_a_b @ T_b_c`` (apply ``T_b_c`` first)."""
    _check_T(T_a_b)
    _check_T(T_b_c)
    return T_a_b @ T_b_c


@numpy_compatible
def invert(T: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform ``T [..., 4, 4]``: ``[[R^T, -R^T t], [0, 1]]`` (exact, no matrix inverse)."""
    _check_T(T)
    return make_transform(*invert_rt(T[..., :3, :3], T[..., :3, 3]))


@numpy_compatible
def invert_rt(R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of the rigid transform ``(R [..., 3, 3], t [..., 3])`` -> ``(R^T, -R^T t)``."""
    _check_rt(R, t)
    Rt = R.transpose(-1, -2)
    return Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1)


@numpy_compatible
def transform_points(R: torch.Tensor, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``x [..., N, 3]`` -> ``R x + t`` for each point (``R [..., 3, 3]``, ``t [..., 3]``)."""
    _check_rt(R, t)
    return x @ R.transpose(-1, -2) + t.unsqueeze(-2)


@numpy_compatible
def apply_transform(T: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Apply ``T [..., 4, 4]`` to points ``x [..., N, 3]``."""
    _check_T(T)
    return transform_points(T[..., :3, :3], T[..., :3, 3], x)


def _quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[n, 4]`` (w, x, y, z) -> rotation matrices ``[n, 3, 3]`` (same dtype)."""
    n = q.shape[0]
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(n, 3, 3)
    return R


def random_rotation(
    n: int = 1,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``n`` rotations uniformly distributed on SO(3) (normalised Gaussian quaternions) -> ``[n, 3, 3]``."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return _quaternion_to_matrix(q).to(dtype=dtype, device=device)


def rotation_grid(
    n: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """``n`` rotations spread evenly over SO(3), deterministic -> ``[n, 3, 3]``.

    Super-Fibonacci spirals (Alexa, CVPR 2022): for :math:`s = i + 1/2`, :math:`r = \\sqrt{s/n}`,
    :math:`r' = \\sqrt{1 - s/n}`, angles :math:`\\alpha = 2\\pi s/\\phi`, :math:`\\beta = 2\\pi s/\\psi` with
    :math:`\\phi = \\sqrt 2` and :math:`\\psi` the real root of :math:`\\psi^4 = \\psi + 4`, the quaternion is
    :math:`(r \\sin\\alpha, r \\cos\\alpha, r' \\sin\\beta, r' \\cos\\beta)`: a low-discrepancy cover of the unit
    quaternions (measured for n = 128: every rotation within 44 deg of a grid rotation, 54 deg for 128 random ones).
    """
    if n < 1:
        raise ValueError(f"n: expected >= 1 rotations, got {n}")
    s = torch.arange(n, dtype=torch.float64) + 0.5
    r, r2 = (s / n).sqrt(), (1 - s / n).sqrt()
    a = 2 * math.pi * s / math.sqrt(2.0)
    b = 2 * math.pi * s / 1.533751168755204288118041
    q = torch.stack([r * a.sin(), r * a.cos(), r2 * b.sin(), r2 * b.cos()], -1)
    return _quaternion_to_matrix(q).to(dtype=dtype, device=device)


@numpy_compatible
def rotation_angle_deg(R: torch.Tensor) -> torch.Tensor:
    r"""Angle in degrees of rotations ``R [..., 3, 3]`` -> ``[...]``: :math:`\arccos((\mathrm{tr}(R) - 1) / 2)`,
    computed as ``atan2`` of its sine (half the norm of the skew part) and cosine, accurate at 0 and 180 degrees
    (where ``arccos`` alone loses half the digits). The one formula of the package for a rotation's angle."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be [..., 3, 3], got {tuple(R.shape)}")
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = skew.norm(dim=-1) / 2
    return torch.rad2deg(torch.atan2(sin, cos.clamp(-1.0, 1.0)))


def camera_roll(R: torch.Tensor) -> torch.Tensor:
    r"""The twist of rotations ``R [..., 3, 3]`` about the camera's optical axis z (rad, in (-pi, pi]) -> ``[...]``:
    the angle :math:`\phi` of the swing-twist split :math:`R = R_\text{swing} R_z(\phi)` (swing about an axis in the
    image plane), ``atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])``. A camera rolled by :math:`\phi` about its axis
    sees the image turned by :math:`-\phi`: the in-plane part of a relative pose, which image features are not
    invariant to (:mod:`cogpose.features.inplane`)."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be [..., 3, 3], got {tuple(R.shape)}")
    return torch.atan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])


@numpy_compatible
def rotation_error_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations in degrees: :func:`rotation_angle_deg` of ``R1^T R2``.

    ``R1, R2 [..., 3, 3]`` -> ``[...]``. Robust to slightly non-orthonormal inputs (BOP GT rotations).
    """
    if R1.shape[-2:] != (3, 3) or R2.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be [..., 3, 3], got {tuple(R1.shape)} and {tuple(R2.shape)}")
    return rotation_angle_deg(R1.transpose(-1, -2) @ R2.to(R1.dtype))


@numpy_compatible
def pose_errors(T_est: torch.Tensor, T_gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation error (deg, :func:`rotation_error_deg`) and translation error (the input's unit) of the rigid
    transforms ``T_est [..., 4, 4]`` against ``T_gt [..., 4, 4]`` -> ``([...], [...])``, float64."""
    _check_T(T_est)
    _check_T(T_gt)
    T_est = T_est.detach().to(torch.float64)
    T_gt = T_gt.detach().to(device=T_est.device, dtype=torch.float64)
    return (rotation_error_deg(T_est[..., :3, :3], T_gt[..., :3, :3]),
            translation_error(T_est[..., :3, 3], T_gt[..., :3, 3]))  # fmt: skip


@numpy_compatible
def translation_error(t1: torch.Tensor, t2: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between translations ``[..., 3]`` -> ``[...]`` (same unit as the input)."""
    return (t1 - t2.to(t1.dtype)).norm(dim=-1)


@numpy_compatible
def orthonormalize(R: torch.Tensor) -> torch.Tensor:
    """Closest rotation (Frobenius) to ``R [..., 3, 3]`` via SVD, with the reflection fixed (det = +1)."""
    U, _, Vh = torch.linalg.svd(R)
    d = torch.det(U @ Vh).sign()
    D = torch.ones(*R.shape[:-1], dtype=R.dtype, device=R.device)
    D[..., -1] = torch.where(d == 0, torch.ones_like(d), d)
    return (U * D.unsqueeze(-2)) @ Vh


@numpy_compatible
def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vector ``[..., 3]`` (angle = norm, radians) -> ``[..., 3, 3]``."""
    theta = axis_angle.norm(dim=-1, keepdim=True)
    k = axis_angle / theta.clamp_min(1e-12)
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*k.shape[:-1], 3, 3)
    s = torch.sin(theta).unsqueeze(-1)
    c = torch.cos(theta).unsqueeze(-1)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(Kx)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


@numpy_compatible
def paper_to_column(R_pq: torch.Tensor, t_pq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper row-vector query->reference ``(R_pq, t_pq)`` -> column-vector ``(R_r_q, t_r_q)``.

    ``Q = P R_pq + 1 t_pq^T``  <=>  ``q = R_pq^T p + t_pq``.
    """
    return R_pq.transpose(-1, -2), t_pq


@numpy_compatible
def column_to_paper(R_r_q: torch.Tensor, t_r_q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`paper_to_column`."""
    return R_r_q.transpose(-1, -2), t_r_q


def deg2rad(x: float) -> float:
    return x * math.pi / 180.0
