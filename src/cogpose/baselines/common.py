"""Shared pieces of the classical baselines: input clouds, object diameter, normals, ICP, scores, results.

All point clouds are in millimetres in their own camera frame. Baselines register the **reference** cloud
(source) onto the **query** cloud (target), so the transformation they estimate is directly
``T_q_r`` (``x_q = R x_r + t``), the package's user-facing result.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np

from cogpose.errors import InputError, require

__all__ = [
    "MIN_POINTS",
    "Cloud",
    "load_cloud",
    "point_spacing",
    "largest_clusters",
    "estimate_diameter",
    "to_o3d",
    "estimate_normals",
    "downsample",
    "centroid_alignment",
    "icp_point_to_plane",
    "evaluate_fitness",
    "make_result",
    "Timings",
    "require_open3d",
]

#: minimum number of valid points a view must give a classical baseline.
MIN_POINTS = 16


def require_open3d():
    """Import open3d or raise :class:`~cogpose.errors.DependencyError` naming the ``baselines`` extra."""
    return require("open3d", "baselines")


class Timings:
    """Collects named wall-clock durations in seconds (``PoseResult.timings``)."""

    def __init__(self) -> None:
        self.values: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.values[name] = self.values.get(name, 0.0) + time.perf_counter() - t

    def finish(self) -> dict[str, float]:
        """Return the sections plus ``total`` (time since construction)."""
        out = dict(self.values)
        out["total"] = time.perf_counter() - self._t0
        return out


@dataclass
class Cloud:
    """A view's masked point cloud.

    Attributes:
        points: ``float64 [N, 3]`` mm in the view's camera frame (after outlier removal).
        raw_count: number of back-projected points before outlier removal.
    """

    points: np.ndarray
    raw_count: int


def load_cloud(view: Any, name: str, remove_outliers: bool = True, eps_spacing: float = 4.0, min_cluster_frac: float = 0.2) -> Cloud:
    """Back-project a masked :class:`~cogpose.data.views.RGBDView` and drop depth outliers.

    Real masks contain background depth at the object border (mixed pixels, a sliver of table seen through a
    gap, ...): on ycbv_real a few percent of the masked points lie up to 35 cm behind the object, which ruins
    diameter estimates, voxel sizes and centroids. With ``remove_outliers`` the cloud is split by Open3D's
    DBSCAN with ``eps = eps_spacing * s`` (``s`` = median nearest-neighbour spacing, ~1 mm at 1 m) and
    ``min_points = 4``; the largest cluster and every cluster with at least ``min_cluster_frac`` of its size
    are kept (so an object cut in two by an occluder keeps both parts).

    Args:
        view: the view (``.points()`` or ``depth``/``K``/``mask`` attributes).
        name: ``"query"`` or ``"reference"``, used in error messages.

    Returns:
        :class:`Cloud` with ``points float64 [N, 3]``.
    """
    if hasattr(view, "points") and callable(view.points):
        pts, _ = view.points()
    else:
        from cogpose.geometry.pointcloud import backproject

        try:
            pts, _ = backproject(np.asarray(view.depth), np.asarray(view.K), np.asarray(view.mask))
        except AttributeError as exc:
            raise InputError(f"{name}: expected an RGBDView, got {type(view).__name__}") from exc
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    n_raw = int(pts.shape[0])
    if n_raw < MIN_POINTS:
        raise InputError(f"{name}: only {n_raw} valid depth points inside the mask; at least {MIN_POINTS} are needed")
    if remove_outliers:
        keep = largest_clusters(pts, eps_spacing=eps_spacing, min_cluster_frac=min_cluster_frac)
        if int(keep.sum()) >= MIN_POINTS:
            pts = pts[keep]
    return Cloud(points=pts, raw_count=n_raw)


def point_spacing(points: np.ndarray, n_sample: int = 500, seed: int = 0) -> float:
    """Median nearest-neighbour distance of ``points [N, 3]``, estimated on ``n_sample`` random points."""
    o3d = require_open3d()
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] < 2:
        return 0.0
    tree = o3d.geometry.KDTreeFlann(to_o3d(pts))
    idx = np.random.default_rng(seed).choice(pts.shape[0], min(n_sample, pts.shape[0]), replace=False)
    d = [np.sqrt(np.asarray(tree.search_knn_vector_3d(pts[i], 2)[2])[-1]) for i in idx]
    return float(np.median(d))


def largest_clusters(points: np.ndarray, eps_spacing: float = 4.0, min_cluster_frac: float = 0.2, min_points: int = 4) -> np.ndarray:
    """``bool [N]``: points in the largest DBSCAN cluster or in clusters >= ``min_cluster_frac`` of it."""
    pts = np.asarray(points, dtype=np.float64)
    spacing = point_spacing(pts)
    if not spacing > 0:
        return np.ones(pts.shape[0], dtype=bool)
    labels = np.asarray(to_o3d(pts).cluster_dbscan(eps=eps_spacing * spacing, min_points=min_points), dtype=np.int64)
    if not (labels >= 0).any():
        return np.ones(pts.shape[0], dtype=bool)
    counts = np.bincount(labels[labels >= 0])
    good = np.nonzero(counts >= min_cluster_frac * counts.max())[0]
    return np.isin(labels, good)


def estimate_diameter(points: np.ndarray, max_points: int = 1024, seed: int = 0) -> float:
    """Approximate diameter (largest point distance) of a cloud ``[N, 3]`` in its units.

    Uses the exact maximum pairwise distance on a random subset of ``max_points`` points plus the two extreme
    points along each principal axis, so the estimate is within a few percent of the true maximum. For a
    single partial view this is the diameter of the *visible* part (a lower bound of the object's).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    sub = pts if pts.shape[0] <= max_points else pts[rng.choice(pts.shape[0], max_points, replace=False)]
    centred = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(centred[rng.choice(pts.shape[0], min(pts.shape[0], 4096), replace=False)], full_matrices=False)
    proj = centred @ vt.T
    extremes = pts[np.concatenate([proj.argmin(0), proj.argmax(0)])]
    sub = np.concatenate([sub, extremes], 0)
    d2 = ((sub[:, None, :] - sub[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None):
    """``[N, 3]`` array -> ``open3d.geometry.PointCloud`` (float64)."""
    o3d = require_open3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def estimate_normals(pcd, radius: float, max_nn: int = 30):
    """Estimate normals in place (hybrid radius / k search) and orient them towards the camera (origin).

    Clouds are in their own camera frame, so the camera centre is the origin; orienting both clouds the same
    way keeps FPFH / PPF features comparable between the views.
    """
    o3d = require_open3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return pcd


def downsample(points: np.ndarray, voxel: float):
    """Voxel-grid downsampling of ``[N, 3]`` -> ``open3d`` cloud (centroid per occupied voxel)."""
    return to_o3d(points).voxel_down_sample(float(voxel))


def centroid_alignment(points_r: np.ndarray, points_q: np.ndarray) -> np.ndarray:
    """``T_q_r`` ``[4, 4]`` with identity rotation that maps the reference centroid onto the query centroid."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(points_q, dtype=np.float64).mean(0) - np.asarray(points_r, dtype=np.float64).mean(0)
    return T


def icp_point_to_plane(source, target, init: np.ndarray, thresholds: Sequence[float], max_iter: int = 50):
    """Coarse-to-fine point-to-plane ICP of ``source`` onto ``target`` (both with normals).

    Point-to-plane ICP linearises the rotation and can jump far away on its first step when the initial
    rotation error is large (seen on ycbv_real at ~50 degrees: fitness 0.98 -> 0.0 after one iteration). A
    stage whose result keeps less than half of the fitness it started from is therefore re-run with
    point-to-point ICP (which never increases its objective), and the number of such fallbacks is returned.

    Args:
        source, target: open3d clouds; ``target`` must have normals.
        init: ``[4, 4]`` initial source -> target transform.
        thresholds: decreasing maximum correspondence distances (mm); one ICP run per value, each starting
            from the previous result.
        max_iter: iterations per run.

    Returns:
        ``(T [4, 4], fitness, inlier_rmse, n_fallbacks)`` of the last run.
    """
    o3d = require_open3d()
    reg = o3d.pipelines.registration
    T = np.asarray(init, dtype=np.float64)
    fitness, rmse, fallbacks = 0.0, float("inf"), 0
    criteria = reg.ICPConvergenceCriteria(max_iteration=int(max_iter))
    for thr in thresholds:
        start_fit, _ = evaluate_fitness(source, target, T, thr)
        res = reg.registration_icp(source, target, float(thr), T, reg.TransformationEstimationPointToPlane(), criteria)
        if res.fitness < 0.5 * start_fit:
            fallbacks += 1
            res = reg.registration_icp(source, target, float(thr), T, reg.TransformationEstimationPointToPoint(), criteria)
        T = np.asarray(res.transformation, dtype=np.float64)
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    return T, fitness, rmse, fallbacks


def evaluate_fitness(source, target, T: np.ndarray, threshold: float) -> tuple[float, float]:
    """Fraction of ``source`` points within ``threshold`` of ``target`` after ``T`` (Open3D ``fitness``) and
    their RMSE; both clouds are open3d clouds."""
    o3d = require_open3d()
    res = o3d.pipelines.registration.evaluate_registration(source, target, float(threshold), np.asarray(T, dtype=np.float64))
    return float(res.fitness), float(res.inlier_rmse)


def make_result(
    T_q_r: np.ndarray,
    score: float,
    points_query: np.ndarray,
    points_reference: np.ndarray,
    timings: dict[str, float],
    extra: dict[str, Any] | None = None,
):
    """Build the package's :class:`~cogpose.estimator.PoseResult` for a baseline.

    Baselines have no per-point confidences: ``conf_query`` / ``conf_reference`` are all ones.
    """
    from cogpose.inference.result import PoseResult

    T = np.asarray(T_q_r, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RuntimeError(f"baseline produced an invalid transform: {T}")
    pq = np.asarray(points_query, dtype=np.float64)
    pr = np.asarray(points_reference, dtype=np.float64)
    return PoseResult(
        R=T[:3, :3].copy(),
        t=T[:3, 3].copy(),
        score=float(np.clip(score, 0.0, 1.0)),
        conf_query=np.ones(pq.shape[0]),
        conf_reference=np.ones(pr.shape[0]),
        points_query=pq,
        points_reference=pr,
        timings=dict(timings),
        extra=dict(extra or {}),
    )
