"""Normal-rectified appearance, a candidate of the wide-baseline feature work (docs/FEATURES.md, candidate c).

Two views far apart see one surface patch with different foreshortening: its image in each is the patch under
another affine map. Sampling the image on a grid laid out *on the surface's tangent plane* (from the depth
normal) removes the foreshortening: the same surface patch gives the same samples in both views, up to the
rotation about the normal, which is fixed here by the camera's up direction projected into the plane (cameras
held roughly upright, as in the renders and in hand-held captures; a rolled camera rotates the patches).

:func:`rectified_patches` samples the patches; :func:`patch_descriptor` turns them into unit vectors (per-channel
zero mean, pooled to a small grid: a normalised-cross-correlation descriptor). ``frame="image"`` lays the grid in
the plane facing the camera instead (the same footprint, no rectification): the control that isolates what
rectification adds.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from cogpose.errors import InputError


def tangent_frames(normals: torch.Tensor, up: tuple[float, float, float] = (0.0, -1.0, 0.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal in-plane axes ``(e1 [N, 3], e2 [N, 3])`` for unit ``normals [N, 3]`` (camera frame): ``e2`` is
    the camera's ``up`` (image up: -y) projected into each tangent plane, ``e1 = e2 x n``; where the normal is
    (nearly) parallel to ``up``, the camera's x axis is projected instead."""
    n = F.normalize(normals.float(), dim=-1)
    upv = torch.tensor(up, dtype=n.dtype, device=n.device).expand_as(n)
    e2 = upv - (upv * n).sum(-1, keepdim=True) * n
    weak = e2.norm(dim=-1) < 1e-3
    if bool(weak.any()):
        x = torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device).expand_as(n)
        alt = x - (x * n).sum(-1, keepdim=True) * n
        e2 = torch.where(weak[:, None], alt, e2)
    e2 = F.normalize(e2, dim=-1)
    return torch.linalg.cross(e2, n), e2


def rectified_patches(rgb: np.ndarray | torch.Tensor, K: np.ndarray | torch.Tensor, points: torch.Tensor,
                      normals: torch.Tensor, radius: float | torch.Tensor, size: int = 16,
                      frame: str = "tangent") -> torch.Tensor:
    """Colour patches ``[N, 3, size, size]`` (in [0, 1]; 0 outside the image) around ``points [N, 3]`` (mm, camera
    frame), sampled bilinearly on a ``size x size`` grid spanning ``[-radius, radius]`` mm of the tangent plane
    (``frame="tangent"``, from ``normals [N, 3]``) or of the plane facing the camera (``frame="image"``).
    ``rgb``: ``uint8 [H, W, 3]``; ``K [3, 3]`` with pixel centres at integer coordinates."""
    if frame not in ("tangent", "image"):
        raise InputError(f"frame: '{frame}' is not 'tangent' or 'image'")
    if points.ndim != 2 or points.shape[-1] != 3 or normals.shape != points.shape:
        raise InputError(f"points / normals: expected [N, 3] each, got {tuple(points.shape)} / {tuple(normals.shape)}")
    img = torch.from_numpy(np.array(rgb, dtype=np.float32)).permute(2, 0, 1)[None] / 255.0  # [1, 3, H, W]
    H, W = img.shape[-2:]
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32)
    p = points.float()
    if frame == "tangent":
        e1, e2 = tangent_frames(normals)
    else:
        e1, e2 = tangent_frames(-F.normalize(p, dim=-1))  # the plane facing the camera along the viewing ray
    r = torch.as_tensor(radius, dtype=torch.float32).reshape(-1, 1, 1, 1) if torch.is_tensor(radius) else float(radius)
    g = torch.linspace(-1.0, 1.0, size)
    s, t = torch.meshgrid(g, -g, indexing="xy")  # s: right, t: up (rows go down the patch)
    X = p[:, None, None] + r * (s[None, ..., None] * e1[:, None, None] + t[None, ..., None] * e2[:, None, None])
    z = X[..., 2].clamp_min(1e-3)
    u = Kt[0, 0] * X[..., 0] / z + Kt[0, 2]
    v = Kt[1, 1] * X[..., 1] / z + Kt[1, 2]
    grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1)  # [N, size, size, 2]
    return F.grid_sample(img.expand(len(p), -1, -1, -1), grid, mode="bilinear", padding_mode="zeros",
                         align_corners=True)  # fmt: skip


def patch_descriptor(patches: torch.Tensor, grid: int = 8) -> torch.Tensor:
    """Unit descriptors ``[N, 3 * grid * grid]`` of patches ``[N, 3, S, S]``: average-pooled to ``grid x grid``,
    each channel's mean removed (a global gain or offset of a view cancels, as in normalised cross-correlation)."""
    x = F.adaptive_avg_pool2d(patches.float(), grid)
    x = x - x.mean(dim=(-1, -2), keepdim=True)
    return F.normalize(x.flatten(1), dim=-1)
