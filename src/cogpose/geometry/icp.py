"""Robust point-to-plane ICP in PyTorch (batched, CPU or GPU, no custom ops), and PCA normals.

Used as the final polish of the estimator: the network's pose is a soft, confidence-weighted solve that is
rarely better than a few millimetres; a few ICP iterations on the observed clouds, restricted to points that
have a close partner, bring it to the sensor's precision (the identity pair is recovered to well under 0.1 deg).

Model: for source points ``x_i`` moved by the current pose, their nearest target points ``y_i`` with normals
``n_i``, the residual ``r_i = n_i . (x_i - y_i)`` is linearised in a small motion ``(w, v)`` (rotation vector,
translation): ``r_i + (x_i x n_i) . w + n_i . v``. Each iteration solves the 6 x 6 weighted normal equations
(float64), with Tukey weights on ``|r_i|`` and pairs farther apart than the current distance gate dropped
(the gate shrinks from ``max_dist`` to ``min_dist`` over the iterations, as in a coarse-to-fine ICP).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from cogpose.geometry.transforms import axis_angle_to_matrix

__all__ = ["estimate_normals", "icp_point_to_plane", "ICPResult", "NearestNeighbours"]


class ICPResult(NamedTuple):
    R: torch.Tensor  # [B, 3, 3] source -> target
    t: torch.Tensor  # [B, 3]
    inlier_frac: torch.Tensor  # [B] share of valid source points within the final gate
    rmse: torch.Tensor  # [B] point-to-plane RMS over those points


class NearestNeighbours:
    """Nearest valid target point of query points, for a fixed batch of targets ``y [B, M, 3]``.

    On the CPU with scipy installed a k-d tree per target is built once and queried at every ICP iteration
    (~20x faster than the brute-force distance matrix at 1k points); otherwise (GPU, or no scipy) chunked
    ``torch.cdist`` on the targets' device, so that nothing leaves the GPU. ``backend``: ``"auto"`` (that choice),
    ``"tree"`` or ``"torch"`` (the GPU's path, on any device: the tests run it on the CPU); the class attribute
    :attr:`default_backend` is what ``"auto"`` means for every search of the pipeline.
    """

    #: what ``backend="auto"`` means ("auto": the k-d tree on the CPU, ``torch.cdist`` elsewhere)
    default_backend = "auto"

    def __init__(self, y: torch.Tensor, y_valid: torch.Tensor | None, chunk: int = 2048, backend: str = "auto"):
        self.y, self.valid, self.chunk = y, y_valid, chunk
        self.trees = None
        if backend == "auto":
            backend = type(self).default_backend
        if backend not in ("auto", "tree", "torch"):
            raise ValueError(f"backend: expected 'auto', 'tree' or 'torch', got {backend!r}")
        if backend == "tree" and y.device.type != "cpu":
            raise ValueError(f"backend: the k-d tree runs on the CPU only, the targets are on {y.device}")
        if backend == "tree" or (backend == "auto" and y.device.type == "cpu"):
            try:
                from scipy.spatial import cKDTree
            except ImportError:  # the core needs only torch + numpy
                cKDTree = None
            if cKDTree is not None:
                self.trees, self.maps = [], []
                for b in range(y.shape[0]):
                    keep = torch.arange(y.shape[1]) if y_valid is None else torch.nonzero(y_valid[b]).flatten()
                    self.trees.append(cKDTree(y[b, keep].double().numpy()))
                    self.maps.append(keep)

    def __call__(self, x: torch.Tensor, upper: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, N, 3]`` -> (distance ``[B, N]``, index into y ``[B, N]``). ``upper``: only neighbours closer
        than this matter (the k-d tree then stops early: the distance of a point without one is ``inf`` and its
        index arbitrary; the brute-force path returns the true distance, which is larger)."""
        if self.trees is not None:
            ds, ids = [], []
            bound = float("inf") if upper is None else float(upper)
            for b, tree in enumerate(self.trees):
                d, i = tree.query(x[b].detach().double().numpy(), k=1, distance_upper_bound=bound,
                                  workers=torch.get_num_threads() if x.shape[1] > 4096 else 1)
                i = np.minimum(i, tree.n - 1)  # misses get index n
                ds.append(torch.from_numpy(d))
                ids.append(self.maps[b][torch.from_numpy(i).long()])
            return torch.stack(ds).to(x.dtype), torch.stack(ids)
        ds, ids = [], []
        for s in range(0, x.shape[1], self.chunk):
            d = torch.cdist(x[:, s : s + self.chunk], self.y)
            if self.valid is not None:
                d = d.masked_fill(~self.valid[:, None, :], float("inf"))
            v, i = d.min(-1)
            ds.append(v)
            ids.append(i)
        return torch.cat(ds, 1), torch.cat(ids, 1)

    def knn(self, x: torch.Tensor, k: int) -> torch.Tensor | None:
        """Indices ``[B, N, k]`` into y of the ``k`` nearest valid targets of ``x [B, N, 3]``, nearest first, from the
        k-d trees: the neighbours of a brute-force ``cdist`` + ``topk`` (up to ties) at a fraction of its cost
        (~1 ms instead of ~7 ms at 1024 points, with exact distances). None without trees (GPU, no scipy, the
        ``"torch"`` backend) or when a target cloud has fewer than ``k`` valid points."""
        if self.trees is None or any(tree.n < k for tree in self.trees):
            return None
        out = []
        for b, tree in enumerate(self.trees):
            _, i = tree.query(x[b].detach().double().numpy(), k=k)
            out.append(self.maps[b][torch.from_numpy(np.asarray(i).reshape(x.shape[1], k)).long()])
        return torch.stack(out)


def estimate_normals(points: torch.Tensor, valid: torch.Tensor | None = None, k: int = 12) -> torch.Tensor:
    """Unit normals ``[B, M, 3]`` of ``points [B, M, 3]`` (camera frame) from the PCA of ``k`` neighbours,
    oriented towards the camera (``n . p < 0``)."""
    B, M, _ = points.shape
    k = min(k, M)
    idx = NearestNeighbours(points, valid).knn(points, k)
    if idx is None:  # GPU, no scipy, or fewer than k valid points: the brute-force distance matrix
        d = torch.cdist(points, points)
        if valid is not None:
            d = d.masked_fill(~valid[:, None, :], float("inf"))
        idx = d.topk(k, dim=-1, largest=False).indices  # [B, M, k]
    nb = points[torch.arange(B, device=points.device)[:, None, None], idx]  # [B, M, k, 3]
    c = nb - nb.mean(2, keepdim=True)
    cov = c.transpose(-1, -2) @ c  # [B, M, 3, 3]
    _, vecs = torch.linalg.eigh(cov.double())
    n = vecs[..., 0].to(points.dtype)
    flip = (n * points).sum(-1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def icp_point_to_plane(
    src: torch.Tensor,
    dst: torch.Tensor,
    dst_normals: torch.Tensor,
    R0: torch.Tensor,
    t0: torch.Tensor,
    max_dist: torch.Tensor | float,
    min_dist: torch.Tensor | float | None = None,
    iters: int = 12,
    src_valid: torch.Tensor | None = None,
    dst_valid: torch.Tensor | None = None,
) -> ICPResult:
    """Align ``src [B, N, 3]`` to ``dst [B, M, 3]`` (normals ``[B, M, 3]``) from ``(R0 [B, 3, 3], t0 [B, 3])``.

    ``max_dist`` / ``min_dist``: the distance gate (same unit as the points; scalar or ``[B]``) at the first and
    last iteration (geometric interpolation; ``min_dist`` defaults to ``max_dist / 4``).
    Returns :class:`ICPResult` (``dst ~= R src + t``).
    """
    B = src.shape[0]
    dev = src.device
    R = R0.to(torch.float64).clone()
    t = t0.to(torch.float64).clone()
    x0 = src.to(torch.float64)
    y = dst.to(torch.float64)
    ny = dst_normals.to(torch.float64)
    vs = torch.ones(src.shape[:2], dtype=torch.bool, device=dev) if src_valid is None else src_valid
    gmax = torch.as_tensor(max_dist, dtype=torch.float64, device=dev).expand(B)
    gmin = gmax / 4 if min_dist is None else torch.as_tensor(min_dist, dtype=torch.float64, device=dev).expand(B)
    inl = torch.zeros(B, dtype=torch.float64, device=dev)
    rmse = torch.zeros(B, dtype=torch.float64, device=dev)
    nn = NearestNeighbours(dst.float(), dst_valid)
    for it in range(int(iters)):
        a = it / max(int(iters) - 1, 1)
        gate = gmax * (gmin / gmax) ** a  # [B]
        x = x0 @ R.transpose(-1, -2) + t[:, None]
        dist, j = nn(x.float(), upper=float(gate.max()))  # pairs beyond the gate are dropped below anyway
        yj = torch.gather(y, 1, j[..., None].expand(-1, -1, 3))
        nj = torch.gather(ny, 1, j[..., None].expand(-1, -1, 3))
        r = ((x - yj) * nj).sum(-1)  # [B, N]
        ok = vs & (dist.double() < gate[:, None])
        c = gate[:, None] / 2  # Tukey scale
        w = ((1 - (r / c).square()).clamp_min(0) ** 2) * ok
        J = torch.cat([torch.cross(x, nj, dim=-1), nj], -1)  # [B, N, 6]
        H = (J * w[..., None]).transpose(1, 2) @ J + 1e-9 * torch.eye(6, dtype=torch.float64, device=dev)
        g = (J * (w * r)[..., None]).sum(1)
        delta = -torch.linalg.solve(H, g.unsqueeze(-1)).squeeze(-1)  # [B, 6]
        enough = ok.sum(1) >= 6
        delta = torch.where(enough[:, None], delta, torch.zeros_like(delta))
        dR = axis_angle_to_matrix(delta[:, :3])
        R = dR @ R
        t = (dR @ t.unsqueeze(-1)).squeeze(-1) + delta[:, 3:]
        n_ok = ok.sum(1).clamp_min(1)
        inl = ok.sum(1).double() / vs.sum(1).clamp_min(1).double()
        rmse = ((r.square() * ok).sum(1) / n_ok).sqrt()
    return ICPResult(R.to(src.dtype), t.to(src.dtype), inl.to(src.dtype), rmse.to(src.dtype))
