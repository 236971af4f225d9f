"""BOP pose-error functions (numpy, vectorised over model points and symmetries).

Definitions follow the BOP toolkit (``bop_toolkit_lib/pose_error.py``, ``visibility.py``, ``misc.py``) and the
BOP Challenge 2019 protocol (Hodan et al., "BOP Challenge 2020 on 6D Object Localization", Sec. 2.2):

* **VSD** (visible surface discrepancy): the model is rendered at the estimated and at the ground-truth pose, both
  depth images are turned into distance images, visibility masks are estimated against the test depth (``bop19``
  mode: a model pixel is visible when it is at most ``delta`` behind the measured surface or the measurement is
  missing), and ``e = (#{p in V_gt & V_est : |D_gt - D_est| >= tau} + #(V_gt xor V_est)) / #(V_gt | V_est)``
  for every misalignment tolerance ``tau`` (a fraction of the diameter when normalised).
* **MSSD** (maximum symmetry-aware surface distance): ``min_S max_x ||T_est x - T_gt S x||`` (mm).
* **MSPD** (maximum symmetry-aware projection distance): ``min_S max_x ||pi(T_est x) - pi(T_gt S x)||`` (px).
* **ADD / ADI**, **RE** (rotation error, degrees) and **TE** (translation error, mm) for completeness.

Poses are model -> camera, ``x_cam = R x + t``, with ``R [3, 3]`` and ``t [3]`` (or ``[3, 1]``) in mm.
Symmetries are ``(R_sym [S, 3, 3], t_sym [S, 3])`` from :func:`cogpose.data.bop_io.symmetry_arrays`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = [
    "BOP19_VSD_TAUS",
    "BOP19_VSD_THRESHOLDS",
    "BOP19_MSSD_THRESHOLDS",
    "BOP19_MSPD_THRESHOLDS",
    "transform_pts",
    "project_pts",
    "mssd",
    "mspd",
    "add",
    "adi",
    "re",
    "te",
    "depth_to_dist",
    "estimate_visib_mask",
    "estimate_visib_mask_gt",
    "estimate_visib_mask_est",
    "overlapping_sphere_projections",
    "vsd",
    "vsd_from_depths",
]

#: BOP19 settings (``scripts/eval_bop19_pose.py``): VSD tolerances tau as fractions of the diameter, and the
#: correctness thresholds of each error. ``np.arange(0.05, 0.51, 0.05)`` there = 0.05, 0.10, ..., 0.50.
BOP19_VSD_TAUS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
BOP19_VSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
BOP19_MSSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: MSPD thresholds in pixels for a 640 px wide image; errors are multiplied by 640 / image_width before comparing.
BOP19_MSPD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))
BOP19_VSD_DELTA: float = 15.0

_CHUNK = 2_000_000  # max (symmetries x points) evaluated at once, bounds memory (~50 MB in float64)


def _rt(R, t) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(t, dtype=np.float64).reshape(3)


def transform_pts(pts: np.ndarray, R, t) -> np.ndarray:
    """``pts [N, 3]`` -> ``R pts + t`` ``[N, 3]``; with ``R [S, 3, 3]`` and ``t [S, 3]`` -> ``[S, N, 3]``."""
    pts = np.asarray(pts, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim == 2:
        return pts @ R.T + t.reshape(3)
    return np.einsum("sij,nj->sni", R, pts) + t.reshape(-1, 1, 3)


def project_pts(pts: np.ndarray, K, R, t) -> np.ndarray:
    """Pinhole projection of model points at a pose, as the toolkit's ``misc.project_pts`` (no pixel offset).

    ``pts [N, 3]``, ``K [3, 3]``, ``R [3, 3] | [S, 3, 3]``, ``t [3] | [S, 3]`` -> ``uv [N, 2] | [S, N, 2]``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    x = transform_pts(pts, R, t)
    p = x @ K.T
    return p[..., :2] / p[..., 2:3]


def _sym_gt_poses(R_gt: np.ndarray, t_gt: np.ndarray, syms) -> tuple[np.ndarray, np.ndarray]:
    """GT pose composed with every symmetry: ``R_gt R_s``, ``R_gt t_s + t_gt`` -> ``[S, 3, 3]``, ``[S, 3]``."""
    if syms is None:
        return R_gt[None], t_gt[None]
    R_s, t_s = syms
    R_s = np.asarray(R_s, dtype=np.float64).reshape(-1, 3, 3)
    t_s = np.asarray(t_s, dtype=np.float64).reshape(-1, 3)
    return np.einsum("ij,sjk->sik", R_gt, R_s), t_s @ R_gt.T + t_gt


def mssd(R_est, t_est, R_gt, t_gt, pts: np.ndarray, syms=None) -> float:
    """Maximum Symmetry-Aware Surface Distance (mm).

    ``pts [N, 3]`` model vertices (models_eval), ``syms = (R_sym [S, 3, 3], t_sym [S, 3])`` including the
    identity (``None`` = no symmetry).
    """
    R_est, t_est = _rt(R_est, t_est)
    R_gt, t_gt = _rt(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    pts_est = transform_pts(pts, R_est, t_est)
    R_g, t_g = _sym_gt_poses(R_gt, t_gt, syms)
    step = max(1, _CHUNK // max(len(pts), 1))
    best = np.inf
    for s0 in range(0, len(R_g), step):
        pts_gt = transform_pts(pts, R_g[s0 : s0 + step], t_g[s0 : s0 + step])  # [s, N, 3]
        e = np.sqrt(((pts_gt - pts_est[None]) ** 2).sum(-1)).max(-1)  # [s]
        best = min(best, float(e.min()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K, pts: np.ndarray, syms=None) -> float:
    """Maximum Symmetry-Aware Projection Distance (px, not yet normalised by the image width)."""
    R_est, t_est = _rt(R_est, t_est)
    R_gt, t_gt = _rt(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    proj_est = project_pts(pts, K, R_est, t_est)
    R_g, t_g = _sym_gt_poses(R_gt, t_gt, syms)
    step = max(1, _CHUNK // max(len(pts), 1))
    best = np.inf
    for s0 in range(0, len(R_g), step):
        proj_gt = project_pts(pts, K, R_g[s0 : s0 + step], t_g[s0 : s0 + step])  # [s, N, 2]
        e = np.sqrt(((proj_gt - proj_est[None]) ** 2).sum(-1)).max(-1)
        best = min(best, float(e.min()))
    return best


def add(R_est, t_est, R_gt, t_gt, pts: np.ndarray) -> float:
    """Average Distance of model points (ADD, Hinterstoisser et al. 2012), mm."""
    R_est, t_est = _rt(R_est, t_est)
    R_gt, t_gt = _rt(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    return float(np.linalg.norm(transform_pts(pts, R_est, t_est) - transform_pts(pts, R_gt, t_gt), axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts: np.ndarray, chunk: int = 2048) -> float:
    """ADD for indistinguishable views (ADI / ADD-S): mean distance to the closest GT-posed point, mm."""
    R_est, t_est = _rt(R_est, t_est)
    R_gt, t_gt = _rt(R_gt, t_gt)
    pts = np.asarray(pts, dtype=np.float64)
    pe = transform_pts(pts, R_est, t_est)
    pg = transform_pts(pts, R_gt, t_gt)
    dmin = np.empty(len(pg))
    for i in range(0, len(pg), chunk):  # nearest estimated point for each GT point
        blk = pg[i : i + chunk]
        d2 = (blk**2).sum(1)[:, None] - 2.0 * blk @ pe.T + (pe**2).sum(1)[None]
        dmin[i : i + chunk] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return float(dmin.mean())


def re(R_est, R_gt) -> float:
    """Rotation error in degrees, ``arccos((tr(R_est R_gt^-1) - 1) / 2)`` (clipped): the BOP toolkit's ``re``
    written as the toolkit does (inverse, not transpose, of the not quite orthonormal GT), so that scores agree
    with the toolkit's digit for digit (tests/test_bop_agreement.py). Every other rotation angle in the package is
    :func:`cogpose.geometry.transforms.rotation_angle_deg`."""
    R_est = np.asarray(R_est, dtype=np.float64).reshape(3, 3)
    R_gt = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    c = (np.trace(R_est @ np.linalg.inv(R_gt)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def te(t_est, t_gt) -> float:
    """Translation error ``||t_est - t_gt||`` (mm)."""
    return float(np.linalg.norm(np.asarray(t_est, np.float64).reshape(3) - np.asarray(t_gt, np.float64).reshape(3)))


# ------------------------------------------------------------------------------------------------ VSD


def depth_to_dist(depth: np.ndarray, K) -> np.ndarray:
    """Depth image ``[H, W]`` (camera z) -> distance from the camera centre ``[H, W]`` float64.

    Uses integer pixel coordinates as the toolkit's ``misc.depth_im_to_dist_im_fast``; 0 stays 0.
    """
    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return np.sqrt((xs[None, :] * depth) ** 2 + (ys[:, None] * depth) ** 2 + depth**2)


def estimate_visib_mask(d_test: np.ndarray, d_model: np.ndarray, delta: float, visib_mode: str = "bop19") -> np.ndarray:
    """Visible part of a rendered model given the test distance image (toolkit ``visibility._estimate_visib_mask``).

    ``bop19``: visible where the model is rendered and ``d_model - d_test <= delta`` or the test value is missing.
    ``bop18``: both valid and ``d_model - d_test <= delta``.
    """
    d_test = np.asarray(d_test)
    d_model = np.asarray(d_model)
    if d_test.shape != d_model.shape:
        raise ValueError(f"distance images differ in shape: {d_test.shape} vs {d_model.shape}")
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    if visib_mode == "bop18":
        return (d_diff <= delta) & (d_test > 0) & (d_model > 0)
    if visib_mode == "bop19":
        return ((d_diff <= delta) | (d_test == 0)) & (d_model > 0)
    raise ValueError(f"unknown visibility mode {visib_mode!r} (bop18 | bop19)")


def estimate_visib_mask_gt(d_test, d_gt, delta: float, visib_mode: str = "bop19") -> np.ndarray:
    """Visibility mask of the model at the GT pose, bool[H, W]."""
    return estimate_visib_mask(d_test, d_gt, delta, visib_mode)


def estimate_visib_mask_est(d_test, d_est, visib_gt, delta: float, visib_mode: str = "bop19") -> np.ndarray:
    """Visibility mask at the estimated pose; pixels visible at the GT pose and covered by the estimate count as
    visible too (so an estimate is not rewarded for hiding behind an occluder), bool[H, W]."""
    visib_est = estimate_visib_mask(d_test, d_est, delta, visib_mode)
    return visib_est | (np.asarray(visib_gt, bool) & (np.asarray(d_est) > 0))


def overlapping_sphere_projections(radius: float, p1, p2) -> bool:
    """Whether the projections of two spheres of ``radius`` centred at ``p1``, ``p2`` (camera frame) may overlap
    (the toolkit's conservative approximation; VSD is 1 when they do not)."""
    p1 = np.asarray(p1, dtype=np.float64).reshape(3)
    p2 = np.asarray(p2, dtype=np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    dist = np.linalg.norm(p1[:2] / p1[2] - p2[:2] / p2[2])
    return bool(dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def vsd_from_depths(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float | None = None,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
    visib_mode: str = "bop19",
) -> np.ndarray:
    """VSD from already rendered depth images (all ``[H, W]`` mm, 0 = none) -> errors float64[len(taus)]."""
    dist_test = depth_to_dist(depth_test, K)
    dist_gt = depth_to_dist(depth_gt, K)
    dist_est = depth_to_dist(depth_est, K)
    visib_gt = estimate_visib_mask_gt(dist_test, dist_gt, delta, visib_mode)
    visib_est = estimate_visib_mask_est(dist_test, dist_est, visib_gt, delta, visib_mode)
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    taus = np.asarray(list(taus), dtype=np.float64)
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        if not diameter or diameter <= 0:
            raise ValueError("vsd: a positive diameter is needed when normalized_by_diameter=True")
        dists = dists / float(diameter)
    if cost_type == "step":
        costs = (dists[None, :] >= taus[:, None]).sum(1).astype(np.float64)
    elif cost_type == "tlinear":
        costs = np.minimum(dists[None, :] / taus[:, None], 1.0).sum(1)
    else:
        raise ValueError(f"unknown VSD pixel cost {cost_type!r} (step | tlinear)")
    return (costs + comp_count) / float(union_count)


def vsd(
    R_est,
    t_est,
    R_gt,
    t_gt,
    depth_test: np.ndarray,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float,
    renderer,
    obj_id: int,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
    depth_gt: np.ndarray | None = None,
) -> np.ndarray:
    """Visible Surface Discrepancy for each ``tau`` -> float64[len(taus)] in [0, 1].

    ``depth_test [H, W]`` is the measured depth (mm, 0 = missing), ``renderer`` a
    :class:`cogpose.eval.renderer.DepthRenderer` holding ``obj_id``. ``depth_gt`` may pass a cached rendering of
    the GT pose.
    """
    depth_est = renderer.render(obj_id, R_est, t_est, K)
    if depth_gt is None:
        depth_gt = renderer.render(obj_id, R_gt, t_gt, K)
    return vsd_from_depths(
        depth_est, depth_gt, depth_test, K, delta, taus, diameter, normalized_by_diameter, cost_type
    )
