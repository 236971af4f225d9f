"""Input checks that pose estimation needs beyond :meth:`RGBDView.validate`.

:meth:`cogpose.data.views.RGBDView.validate` checks one view's arrays (dtypes, sizes, empty mask, NaN/inf depth,
intrinsics, at least 32 valid depth points). Estimating a pose from a query / reference *pair* also needs the
object to be inside the documented sensor range, its cloud not to be degenerate, and both clouds to be of a
similar size. :func:`check_pair` runs all of this and raises :class:`~cogpose.errors.InputError` with one line
naming the offending input (``--device`` is resolved by :func:`cogpose.device.resolve_device`).

Documented limits (docs/USAGE.md):

* **Sensor range** :data:`SENSOR_RANGE_MM` = 100 mm .. 10 m for the *median* depth inside the mask (consumer
  RGB-D sensors: RealSense D4xx ~ 0.1 .. 10 m, Kinect v2 0.5 .. 4.5 m, structured light 0.3 .. 3 m). Outside it the
  depth is almost surely in the wrong unit (a wrong ``depth_scale``) or the mask is on the background.
* **Planar clouds**: smallest robust PCA extent < :data:`PLANAR_RATIO` (1 %) of the largest. A plane leaves the
  rotation about its normal and the in-plane translation unobservable from geometry.
* **Almost empty after masking**: fewer than :data:`MIN_POINTS` valid depth points inside the mask.
* **Scale mismatch**: the largest robust extents of query and reference differ by more than
  :data:`MAX_SCALE_RATIO` (3x). Partial views of one object rarely differ that much; a factor of 10 is the
  signature of a wrong ``depth_scale`` or a mask on another object. This is an **error** by default
  (``allow_scale_mismatch=True`` / ``cogpose estimate --allow-scale-mismatch`` turns it into a warning), because
  COG normalises both clouds by the reference's radius and cannot recover a scale change.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


import numpy as np

from cogpose.data.validation import load_pose_file, parse_pose  # noqa: F401  (re-exported)
from cogpose.errors import InputError

__all__ = [
    "SENSOR_RANGE_MM",
    "MAX_SCALE_RATIO",
    "PLANAR_RATIO",
    "MIN_POINTS",
    "ViewStats",
    "PairReport",
    "view_stats",
    "check_view",
    "check_pair",
    "parse_pose",
    "load_pose_file",
    "inlier_mask",
]

#: accepted median object depth (mm): 100 mm .. 10 m.
SENSOR_RANGE_MM: tuple[float, float] = (100.0, 10000.0)
#: largest accepted ratio of the query / reference cloud sizes.
MAX_SCALE_RATIO: float = 3.0
#: a cloud whose smallest extent is below this fraction of its largest is planar.
PLANAR_RATIO: float = 0.01
#: minimum number of valid depth points inside a mask (same as the data layer's MIN_MASK_POINTS).
MIN_POINTS: int = 32
#: percentiles used for robust extents (ignore the 2 % most extreme points on each side: flying pixels).
_ROBUST_PCT = (2.0, 98.0)


@dataclass
class ViewStats:
    """Summary of one view's masked cloud.

    Attributes:
        n_points: valid depth pixels inside the mask.
        median_depth_mm: median depth inside the mask (valid pixels only).
        extents_mm: ``[3]`` robust extents (inliers, 2nd..98th percentile) along the principal axes, largest first.
        centroid_mm: ``[3]`` mean of the inlier cloud in the camera frame.
    """

    n_points: int
    median_depth_mm: float
    extents_mm: np.ndarray
    centroid_mm: np.ndarray

    @property
    def size_mm(self) -> float:
        """Largest robust extent (mm)."""
        return float(self.extents_mm[0])

    @property
    def planarity(self) -> float:
        """Smallest / largest extent (0 = perfectly planar or a line)."""
        return float(self.extents_mm[2] / max(self.extents_mm[0], 1e-12))


@dataclass
class PairReport:
    """Result of :func:`check_pair`: both views' stats, the size ratio and non-fatal warnings."""

    query: ViewStats
    reference: ViewStats
    scale_ratio: float
    warnings: list[str] = field(default_factory=list)


def _label(view: Any, role: str) -> str:
    name = getattr(view, "name", "") or ""
    return f"{role} view '{name}'" if name else f"{role} view"


def inlier_mask(points: np.ndarray, factor: float = 3.0) -> np.ndarray:
    """``bool [N]``: points within ``factor`` x the median distance to the coordinate-wise median point.

    Removes mask bleeding (background tens of cm behind the object, occluder edges in front of it) without
    touching the object: no point of a solid of any shape is farther than ~2x the median distance from its
    centre. Falls back to all points when fewer than half would remain.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    dist = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
    keep = dist <= factor * float(np.median(dist))
    if np.count_nonzero(keep) < max(3, len(pts) // 2):
        keep[:] = True
    return keep


def view_stats(points: np.ndarray) -> ViewStats:
    """Statistics of a camera-frame cloud ``points [N, 3]`` (mm); ``N >= 1``.

    Real masks bleed onto the background and onto occluders (a few % of the pixels lie tens of cm away), so
    the extents are measured on the inliers: points within 3x the median distance to the coordinate-wise
    median point, then the 2nd..98th percentile along the inliers' principal axes.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"points: expected a non-empty [N, 3] array, got shape {pts.shape}")
    inl = pts[inlier_mask(pts)]
    centroid = inl.mean(0)
    centred = inl - centroid
    if len(inl) >= 3:
        # principal axes from the SVD of the centred inlier cloud; extents measured along them
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt.T  # [N, 3]
    else:
        proj = centred
    lo, hi = np.percentile(proj, _ROBUST_PCT, axis=0)
    ext = np.sort(np.abs(hi - lo))[::-1]
    return ViewStats(
        n_points=len(pts),
        median_depth_mm=float(np.median(pts[:, 2])),
        extents_mm=ext.astype(np.float64),
        centroid_mm=centroid,
    )


def check_view(view: Any, role: str = "query") -> ViewStats:
    """Validate one :class:`~cogpose.data.views.RGBDView` for pose estimation; return its :class:`ViewStats`.

    Runs ``view.validate()`` (sizes, dtypes, NaN/inf, intrinsics, empty mask, < 32 points) and then the sensor
    range and planarity checks. Raises :class:`InputError` ``"<role> view '<name>': <problem>"``.
    """
    view.validate(min_points=MIN_POINTS)
    valid = view.mask & (view.depth > 0)
    n = int(np.count_nonzero(valid))
    label = _label(view, role)
    if n < MIN_POINTS:  # validate() already checks this; kept for views validated with a lower threshold
        raise InputError(f"{label}: almost empty after masking: {n} valid depth points inside the mask (need {MIN_POINTS})")
    med = float(np.median(view.depth[valid]))
    lo, hi = SENSOR_RANGE_MM
    if med < lo or med > hi:
        where = "too near" if med < lo else "too far"
        raise InputError(
            f"{label}: object {where}: median depth inside the mask is {med:.1f} mm, outside the supported "
            f"sensor range {lo:.0f}..{hi:.0f} mm (wrong depth_scale in camera.json, or a mask on the background?)"
        )
    pts, _ = view.points()
    stats = view_stats(pts)
    if stats.planarity < PLANAR_RATIO:
        raise InputError(
            f"{label}: the masked point cloud is planar (smallest extent {stats.extents_mm[2]:.2f} mm is "
            f"{100 * stats.planarity:.2f}% of the largest {stats.extents_mm[0]:.1f} mm, limit {100 * PLANAR_RATIO:.0f}%): "
            "the pose is not observable from its geometry"
        )
    return stats


def check_pair(query: Any, reference: Any, allow_scale_mismatch: bool = False, max_scale_ratio: float = MAX_SCALE_RATIO) -> PairReport:
    """Check a query / reference pair of :class:`~cogpose.data.views.RGBDView` before estimating a pose.

    Args:
        query, reference: the two views (validated here).
        allow_scale_mismatch: report a size ratio above ``max_scale_ratio`` as a warning instead of an error.
        max_scale_ratio: largest accepted ratio of the two clouds' largest robust extents.

    Returns:
        :class:`PairReport` (stats of both views, the size ratio, warnings).

    Raises:
        InputError: one line naming the view and the problem.
    """
    qs = check_view(query, "query")
    rs = check_view(reference, "reference")
    ratio = max(qs.size_mm, rs.size_mm) / max(min(qs.size_mm, rs.size_mm), 1e-9)
    warnings: list[str] = []
    if ratio > max_scale_ratio:
        msg = (
            f"query and reference clouds differ in size by {ratio:.1f}x (query {qs.size_mm:.1f} mm, reference "
            f"{rs.size_mm:.1f} mm, limit {max_scale_ratio:g}x): check depth_scale in both camera.json files and "
            "that both masks show the same object"
        )
        if not allow_scale_mismatch:
            raise InputError(msg + " (--allow-scale-mismatch to continue anyway)")
        warnings.append(msg)
    return PairReport(query=qs, reference=rs, scale_ratio=float(ratio), warnings=warnings)




