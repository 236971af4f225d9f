"""Point-cloud operations: back-projection, sampling, nearest neighbours, Chamfer distances.

Shapes follow ``[B, N, 3]`` (batched) unless stated. Pixel convention (OpenCV / BOP): pixel ``(u, v)``
(``u`` = column, ``v`` = row) has its centre at integer coordinates, so
``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``. Depth is in millimetres and 0 means "no measurement".
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.geometry._compat import numpy_compatible

__all__ = [
    "robust_extent",
    "robust_extents",
    "backproject",
    "project",
    "farthest_point_sample",
    "random_subsample",
    "Subsample",
    "pairwise_sq_dist",
    "knn",
    "nn_distance",
    "chamfer_distance",
]


def backproject(depth_mm, K, mask=None):
    """Back-project a (masked) depth map to a point cloud in the camera frame.

    Args:
        depth_mm: ``[H, W]`` depth in mm (numpy or torch); ``0``, negative and non-finite values are invalid.
        K: ``[3, 3]`` intrinsics.
        mask: optional ``[H, W]`` bool; only pixels inside the mask are used.

    Returns:
        ``points [N, 3]`` float32 (mm) and ``uv [N, 2]`` int64 pixel indices ``(u, v)`` of each point, in
        row-major pixel order. numpy in -> numpy out.
    """
    is_np = not isinstance(depth_mm, torch.Tensor)
    depth = torch.as_tensor(np.asarray(depth_mm) if is_np else depth_mm)
    if depth.ndim != 2:
        raise InputError(f"depth: expected a [H, W] map, got shape {tuple(depth.shape)}")
    Kt = torch.as_tensor(np.asarray(K) if not isinstance(K, torch.Tensor) else K, dtype=torch.float64)
    if Kt.shape != (3, 3):
        raise InputError(f"K: expected a 3x3 matrix, got shape {tuple(Kt.shape)}")
    if not torch.isfinite(Kt).all() or Kt[0, 0] <= 0 or Kt[1, 1] <= 0:
        raise InputError("K: intrinsics must be finite with positive focal lengths")
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask).to(torch.bool)
        if m.shape != depth.shape:
            raise InputError(f"mask: shape {tuple(m.shape)} differs from depth shape {tuple(depth.shape)}")
        valid &= m.to(depth.device)
    v, u = torch.nonzero(valid, as_tuple=True)
    z = depth[v, u].to(torch.float64)
    fx, fy, cx, cy = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2]
    x = (u.to(torch.float64) - cx) * z / fx
    y = (v.to(torch.float64) - cy) * z / fy
    pts = torch.stack([x, y, z], -1).to(torch.float32)
    uv = torch.stack([u, v], -1).to(torch.int64)
    if is_np:
        return pts.numpy(), uv.numpy()
    return pts, uv


@numpy_compatible
def project(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project camera-frame points ``[..., N, 3]`` to pixel coordinates ``[..., N, 2]`` (u, v)."""
    K = K.to(points.dtype)
    p = points @ K.transpose(-1, -2)
    return p[..., :2] / p[..., 2:3].clamp_min(1e-9)


def farthest_point_sample(
    points: torch.Tensor,
    k: int,
    valid: torch.Tensor | None = None,
    random_start: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Batched farthest point sampling.

    Args:
        points: ``[B, N, 3]`` (or ``[N, 3]``).
        k: number of samples.
        valid: optional ``[B, N]`` bool; invalid points are never selected (unless fewer than ``k`` are
            valid, in which case valid points repeat).
        random_start: start from a random valid point (``generator``) instead of the first valid one
            (deterministic default).

    Returns:
        ``idx [B, k]`` int64 (``[k]`` for unbatched input).
    """
    squeeze = points.ndim == 2
    if squeeze:
        points = points[None]
        valid = None if valid is None else valid[None]
    B, N, _ = points.shape
    if N == 0:
        raise InputError("points: cannot sample from an empty cloud")
    dev = points.device
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=dev)
    pts = points.detach().float()
    # distance to the selected set; invalid points get -1 so they are never the argmax
    dist = torch.full((B, N), float("inf"), device=dev)
    dist = torch.where(valid, dist, torch.full_like(dist, -1.0))
    idx = torch.empty(B, k, dtype=torch.int64, device=dev)
    if random_start:
        r = torch.rand(B, N, generator=generator).to(dev)
        cur = torch.where(valid, r, torch.full_like(r, -1.0)).argmax(-1)
    else:
        cur = valid.to(torch.int8).argmax(-1)  # first valid point
    if dev.type == "cpu":
        # the same loop in numpy: k tiny steps, where torch's per-op overhead is most of the time (~10x slower at
        # 1024 points); the arithmetic (float32, the same order) and the first-maximum argmax are the same
        idx = torch.from_numpy(_fps_numpy(pts.numpy(), dist.numpy(), valid.numpy(), cur.numpy(), k))
        return idx[0] if squeeze else idx
    ar = torch.arange(B, device=dev)
    for i in range(k):
        idx[:, i] = cur
        d = ((pts - pts[ar, cur].unsqueeze(1)) ** 2).sum(-1)
        dist = torch.where(valid, torch.minimum(dist, d), dist)
        cur = dist.argmax(-1)
    return idx[0] if squeeze else idx


def _fps_numpy(pts: np.ndarray, dist: np.ndarray, valid: np.ndarray, cur: np.ndarray, k: int) -> np.ndarray:
    """:func:`farthest_point_sample`'s loop for ``pts [B, N, 3]`` float32 from the start indices ``cur [B]``
    (``dist``: inf on valid points, -1 on invalid ones, which ``minimum`` keeps)."""
    B = pts.shape[0]
    idx = np.empty((B, k), dtype=np.int64)
    for b in range(B):
        x, y, z = (np.ascontiguousarray(pts[b, :, c]) for c in range(3))
        db = dist[b].copy()
        c = int(cur[b])
        for i in range(k):
            idx[b, i] = c
            dx, dy, dz = x - x[c], y - y[c], z - z[c]
            np.minimum(db, dx * dx + dy * dy + dz * dz, out=db)
            c = int(db.argmax())
    return idx


class Subsample(NamedTuple):
    """Result of :func:`random_subsample`: ``points [n, 3]``, ``idx [n]`` into the input, ``valid [n]``."""

    points: torch.Tensor
    idx: torch.Tensor
    valid: torch.Tensor


def random_subsample(points, n: int, generator: torch.Generator | None = None) -> Subsample:
    """Randomly pick ``n`` points of ``points [N, 3]`` without replacement.

    When ``N < n`` all points are kept (in random order) and the rest is padded by repeating randomly chosen
    points, with ``valid = False`` on the padding so losses and pooling can ignore it. numpy in -> numpy out.
    """
    is_np = isinstance(points, np.ndarray)
    pts = torch.as_tensor(points)
    N = pts.shape[0]
    if N == 0:
        raise InputError("points: cannot subsample an empty cloud")
    perm = torch.randperm(N, generator=generator)
    if N >= n:
        idx = perm[:n]
        valid = torch.ones(n, dtype=torch.bool)
    else:
        pad = torch.randint(0, N, (n - N,), generator=generator)
        idx = torch.cat([perm, pad])
        valid = torch.cat([torch.ones(N, dtype=torch.bool), torch.zeros(n - N, dtype=torch.bool)])
    idx = idx.to(pts.device)
    out = Subsample(pts[idx], idx, valid.to(pts.device))
    if is_np:
        return Subsample(*(t.numpy() for t in out))
    return out


@numpy_compatible
def pairwise_sq_dist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances ``[B, N, D] x [B, M, D] -> [B, N, M]`` (clamped at 0)."""
    xx = (x * x).sum(-1, keepdim=True)
    yy = (y * y).sum(-1).unsqueeze(-2)
    if x.ndim == 3 and y.ndim == 3:
        # |x|^2 + |y|^2 - 2 x.y in one fused product-accumulate (3 passes over [B, N, M] instead of 5: this sits
        # in the training losses and the kNN of every forward)
        return torch.baddbmm(xx + yy, x, y.transpose(-1, -2), alpha=-2).clamp_min_(0)
    d = xx + yy - 2 * x @ y.transpose(-1, -2)
    return d.clamp_min(0)


@numpy_compatible
def knn(x: torch.Tensor, y: torch.Tensor, k: int, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours in ``y [B, M, 3]`` of each point of ``x [B, N, 3]``.

    Returns ``(dist2 [B, N, k], idx [B, N, k])`` sorted by distance. Rows are processed in chunks so the
    ``[B, N, M]`` distance matrix is never held at once for large ``N``.
    """
    if k > y.shape[-2]:
        raise InputError(f"knn: k={k} exceeds the number of reference points {y.shape[-2]}")
    ds, ids = [], []
    for s in range(0, x.shape[-2], chunk):
        d = pairwise_sq_dist(x[..., s : s + chunk, :], y)
        dv, iv = d.topk(k, dim=-1, largest=False)
        ds.append(dv)
        ids.append(iv)
    return torch.cat(ds, -2), torch.cat(ids, -2)


@numpy_compatible
def nn_distance(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance from each point of ``x [B, N, 3]`` to its nearest neighbour in ``y [B, M, 3]``.

    Returns ``(dist [B, N], idx [B, N])`` (Euclidean, not squared).
    """
    d2, idx = knn(x, y, 1)
    return d2[..., 0].sqrt(), idx[..., 0]


@numpy_compatible
def chamfer_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance ``0.5 (mean_x d(x, Y) + mean_y d(y, X))`` -> ``[B]``."""
    dx, _ = nn_distance(x, y)
    dy, _ = nn_distance(y, x)
    return 0.5 * (dx.mean(-1) + dy.mean(-1))


def robust_extent(points: np.ndarray | torch.Tensor, trim: float = 3.0) -> float:
    """The size of a cloud ``[N, 3]`` that a few stray points do not inflate: twice the largest distance from their
    centroid of the points within ``trim`` x the median distance from the coordinate-wise median (mask errors and
    depth's flying pixels put background points tens of centimetres behind an object; measured on the synthetic
    validation views, twice the largest distance of all points exceeds the object's diameter by 1.5x on 30 % of
    them and by 4.6x on 10 %). A clean cloud keeps its extent: even a thin rod's ends lie within twice its median
    distance. One cloud of :func:`robust_extents`."""
    P = torch.as_tensor(np.asarray(points) if not torch.is_tensor(points) else points).double()
    if P.ndim != 2 or P.shape[-1] != 3:
        raise InputError(f"robust_extent: points must be [N, 3], got {tuple(P.shape)}")
    if P.shape[0] == 0:
        return 0.0
    return float(robust_extents(P[None], trim=trim)[0])


def robust_extents(points: torch.Tensor, valid: torch.Tensor | None = None, trim: float = 3.0) -> torch.Tensor:
    """:func:`robust_extent` of each cloud of a batch: ``points [B, N, 3]``, ``valid [B, N]`` bool (None: all)
    -> ``[B]`` (0 for a cloud without valid points). Without autograd (a size, not a function to train through)."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise InputError(f"robust_extents: points must be [B, N, 3], got {tuple(points.shape)}")
    with torch.no_grad():
        P = points.double()
        v = torch.ones(P.shape[:2], dtype=torch.bool, device=P.device) if valid is None else valid.bool()
        nan = torch.full_like(P, float("nan"))
        med = torch.nanmedian(torch.where(v[..., None], P, nan), dim=1).values  # [B, 3]
        d = (P - med[:, None]).norm(dim=-1)
        dmed = torch.nanmedian(torch.where(v, d, torch.full_like(d, float("nan"))), dim=1).values  # [B]
        keep = v & ((d <= trim * dmed[:, None]) | ~(dmed[:, None] > 0))
        w = keep.double()
        cen = (P * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1)
        ext = 2 * ((P - cen[:, None]).norm(dim=-1) * w).amax(1)
        return torch.nan_to_num(ext, nan=0.0).to(points.dtype)
