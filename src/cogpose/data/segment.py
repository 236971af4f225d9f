"""Masks from a prompt: a depth-only segmenter for one object under a box or a point.

For users without an image segmenter. Given a depth map (mm, 0 = missing), the intrinsics and a prompt,

* a **box** ``x0, y0, x1, y1`` (pixels, both corners inclusive, so a BOP ``[x, y, w, h]`` box is
  ``x, y, x + w, y + h``), or
* a **point** ``u, v`` (pixel column, row) on the object,

:func:`segment_box` / :func:`segment_point` return a ``bool [H, W]`` object mask computed from depth alone:

1. back-project the pixels of a region around the prompt (the box plus a ring around it, or a window of
   ``2 * point_window_mm`` at the point's depth around the point);
2. fit the supporting plane (table, floor, wall) by RANSAC on the *surroundings*: the ring around the box, or the
   whole window around the point, and refine it by least squares on its inliers;
3. remove every pixel on the plane or behind it (signed distance towards the camera below a depth-relative
   tolerance);
4. split what is left into 3D-connected clusters: two neighbouring pixels (8-neighbourhood) are connected when their
   depths differ by less than ``max(jump_mm, jump_rel * z)``, so depth edges (an occluder in front, the background
   behind) cut clusters apart. Objects that touch (one leaning on or standing on another) have no depth step
   between them but a *concave crease*: pixels lying farther than the line through their neighbours
   ``crease_baseline_mm`` away (in any of 4 directions) by more than ``max(crease_mm, crease_rel * z)`` are cut
   too, and given back afterwards to the depth-connected cluster next to them;
5. keep the cluster under the prompt. For a box: the cluster with the most pixels inside the box times the
   fraction of its pixels inside the box (what continues far outside a tight box, an occluder, a neighbour, the
   background, loses), plus the parts that lie almost entirely in the box (``part_frac`` of their pixels, at least
   ``part_size`` of the chosen cluster: the inside of a mug behind its rim). For a point: the cluster holding the
   point (or the nearest pixel with depth within ``point_search_px``);
6. close small holes at depth edges: zero-depth pixels inside the box (or window) enclosed by the cluster or
   bridged by a small morphological closing join the mask. Depth is never invented: the mask may contain pixels
   without depth (as any segmenter's mask does), :attr:`RGBDView.valid_mask` ignores them, and pixels that *have*
   depth join the mask only through step 4.

A wrong prompt raises one :class:`~cogpose.errors.InputError` naming the prompt and the problem: an empty or
degenerate box, a box or point off the image, no valid depth under the point or in the box, or nothing left
once the plane is removed.

numpy only, plus ``scipy`` (``cogpose[data]``) imported when a mask is computed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cogpose.errors import InputError, require

__all__ = [
    "SegmentParams",
    "Plane",
    "Segmentation",
    "parse_box",
    "parse_point",
    "check_box",
    "fit_plane_ransac",
    "segment_box",
    "segment_point",
    "segment_depth",
    "segment_folder",
    "interior_point",
    "bop_prompt_ious",
]


@dataclass(frozen=True)
class SegmentParams:
    """Tuning of the depth segmenter (defaults measured on ``../shared/data/ycbv_real``, docs/USAGE.md).

    Attributes:
        plane_tol_mm, plane_tol_rel: a pixel is on the plane when its distance is below
            ``max(plane_tol_mm, plane_tol_rel * z)`` (z = its depth, mm).
        jump_mm, jump_rel: neighbouring pixels are connected when their depths differ by less than
            ``max(jump_mm, jump_rel * z)``.
        crease_baseline_mm, crease_mm, crease_rel: concave creases (step 4): baseline of the line test (mm at the
            region's median depth, converted to pixels), and the distance behind that line that makes a crease.
        smooth_px: depth is averaged over a ``(2 smooth_px + 1)^2`` window for the crease test only.
        ring_frac, ring_min_px: width of the ring around a box used to fit the plane: ``ring_frac`` of the
            box's larger side, at least ``ring_min_px`` pixels.
        part_frac, part_size: extra clusters kept with a box prompt (step 5).
        point_window_mm: half-size (mm, at the point's depth) of the window searched around a point.
        point_search_px: a point on a pixel without depth uses the nearest valid pixel within this radius.
        ransac_iters: RANSAC plane hypotheses.
        min_plane_inliers: a plane is used only when at least this fraction of the surroundings lies on it.
        close_px_frac, close_px_min: radius of the hole-closing disc, a fraction of the box's (or the cluster's)
            smaller side, at least ``close_px_min`` pixels.
        min_points: the fewest pixels with depth a prompt / a mask must have.
        seed: RANSAC seed (results are deterministic).
    """

    plane_tol_mm: float = 5.0
    plane_tol_rel: float = 0.006
    jump_mm: float = 6.0
    jump_rel: float = 0.01
    crease_baseline_mm: float = 8.0
    crease_mm: float = 3.0
    crease_rel: float = 0.003
    smooth_px: int = 1
    ring_frac: float = 0.25
    ring_min_px: int = 12
    part_frac: float = 0.9
    part_size: float = 0.1
    point_window_mm: float = 300.0
    point_search_px: int = 4
    ransac_iters: int = 300
    min_plane_inliers: float = 0.2
    close_px_frac: float = 0.05
    close_px_min: int = 2
    min_points: int = 32
    seed: int = 0


@dataclass(frozen=True)
class Plane:
    """``n . x + d = 0`` in the camera frame (mm), ``n`` a unit normal pointing towards the camera (``d > 0``)."""

    normal: np.ndarray
    d: float
    inlier_fraction: float

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``[N]`` (mm) of camera-frame points ``[N, 3]``; positive on the camera's side."""
        return np.asarray(points, np.float64) @ self.normal + self.d


@dataclass
class Segmentation:
    """Result of :func:`segment_box` / :func:`segment_point`.

    Attributes:
        mask: ``bool [H, W]`` object mask.
        plane: the removed supporting plane, or ``None`` when the surroundings hold no dominant plane.
        prompt: ``("box", (x0, y0, x1, y1))`` or ``("point", (u, v))`` as used (box clipped to the image).
        info: counts for logs: ``pixels`` (mask), ``depth_pixels`` (mask pixels with depth), ``plane_removed``
            (pixels removed as the plane, in the box or in the point's window), ``clusters`` (in the box / window),
            ``holes_closed`` (mask pixels without depth).
    """

    mask: np.ndarray
    plane: Plane | None
    prompt: tuple[str, tuple[int, ...]]
    info: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ prompts
def _parse_numbers(text: str | Sequence[float], count: int, name: str, form: str) -> list[float]:
    if isinstance(text, str):
        parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    else:
        parts = list(text)
    try:
        vals = [float(p) for p in parts]
    except (TypeError, ValueError):
        raise InputError(f"{name} {text!r}: expected {count} numbers {form}") from None
    if len(vals) != count:
        raise InputError(f"{name} {text!r}: expected {count} numbers {form}, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{name} {text!r}: NaN or inf in the prompt")
    return vals


def parse_box(text: str | Sequence[float], name: str = "box") -> tuple[int, int, int, int]:
    """``"x0,y0,x1,y1"`` (or 4 numbers) -> integer pixel box, corners inclusive; checks only its form."""
    x0, y0, x1, y1 = (int(round(v)) for v in _parse_numbers(text, 4, name, "x0,y0,x1,y1 (pixels)"))
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"{name} {x0},{y0},{x1},{y1}: empty or degenerate box (needs x1 > x0 and y1 > y0)")
    return x0, y0, x1, y1


def parse_point(text: str | Sequence[float], name: str = "point") -> tuple[int, int]:
    """``"u,v"`` (or 2 numbers) -> integer pixel (column, row)."""
    u, v = (int(round(x)) for x in _parse_numbers(text, 2, name, "u,v (pixel column, row)"))
    return u, v


def check_box(box: Sequence[float], shape: tuple[int, int], name: str = "box") -> tuple[int, int, int, int]:
    """Validate a box against an image of ``shape (H, W)`` and clip it; raises :class:`InputError`."""
    x0, y0, x1, y1 = parse_box(box, name)
    H, W = shape
    label = f"{name} {x0},{y0},{x1},{y1}"
    if x1 < 0 or y1 < 0 or x0 > W - 1 or y0 > H - 1:
        raise InputError(f"{label}: box lies outside the {W}x{H} image")
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)
    if cx1 <= cx0 or cy1 <= cy0:
        raise InputError(f"{label}: box is degenerate once clipped to the {W}x{H} image")
    return cx0, cy0, cx1, cy1


# ------------------------------------------------------------------------------------------------ geometry
def _backproject(z: np.ndarray, K: np.ndarray, x_off: int, y_off: int) -> np.ndarray:
    """Points ``[h, w, 3]`` (mm) of a depth crop whose top-left pixel is ``(x_off, y_off)``."""
    h, w = z.shape
    u = np.arange(x_off, x_off + w, dtype=np.float64)[None, :]
    v = np.arange(y_off, y_off + h, dtype=np.float64)[:, None]
    zz = z.astype(np.float64)
    x = (u - K[0, 2]) * zz / K[0, 0]
    y = (v - K[1, 2]) * zz / K[1, 1]
    return np.stack([x, y, zz], -1)


def _tolerance(z: np.ndarray, absolute: float, relative: float) -> np.ndarray:
    return np.maximum(absolute, relative * z)


def fit_plane_ransac(points: np.ndarray, tol: np.ndarray, iters: int, rng: np.random.Generator,
                     max_score_points: int = 4000) -> tuple[Plane, np.ndarray] | None:
    """RANSAC plane through ``points [N, 3]`` with per-point inlier tolerance ``tol [N]`` (mm).

    Hypotheses from random triples are scored on at most ``max_score_points`` points; the best one is refined by
    least squares (SVD) on its inliers, twice. Returns ``(plane, inlier bool [N])`` or ``None`` for fewer than
    3 points or only degenerate triples. The normal points towards the camera (origin).
    """
    n_pts = len(points)
    if n_pts < 3:
        return None
    pts = np.asarray(points, np.float64)
    score_idx = rng.choice(n_pts, size=min(n_pts, max_score_points), replace=False)
    sp, st = pts[score_idx], tol[score_idx]
    tri = rng.integers(0, n_pts, size=(iters, 3))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-9
    if not ok.any():
        return None
    nrm = nrm[ok] / length[ok, None]
    d = -(nrm * a[ok]).sum(1)
    scores = (np.abs(sp @ nrm.T + d[None, :]) < st[:, None]).sum(0)
    best = int(np.argmax(scores))
    normal, offset = nrm[best], float(d[best])
    inl = np.abs(pts @ normal + offset) < tol
    for _ in range(2):
        if inl.sum() < 3:
            break
        q = pts[inl]
        centre = q.mean(0)
        _, _, vt = np.linalg.svd(q - centre, full_matrices=False)
        normal = vt[2]
        offset = float(-normal @ centre)
        inl = np.abs(pts @ normal + offset) < tol
    if offset < 0:  # orient towards the camera at the origin
        normal, offset = -normal, -offset
    return Plane(normal=normal, d=offset, inlier_fraction=float(inl.mean())), inl


def _components(z: np.ndarray, keep: np.ndarray, params: SegmentParams) -> tuple[np.ndarray, int]:
    """Labels ``int [h, w]`` (-1 = not kept) of the depth-connected clusters of ``keep``, and their number."""
    csgraph = require("scipy.sparse.csgraph", "data")
    sparse = require("scipy.sparse", "data")
    h, w = z.shape
    idx = np.full((h, w), -1, dtype=np.int64)
    n = int(keep.sum())
    idx[keep] = np.arange(n)
    rows, cols = [], []
    # right, down, down-right, down-left neighbours: every 8-neighbour pair once
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ys0, ys1 = slice(0, h - dy), slice(dy, h)
        xs0, xs1 = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        za, zb = z[ys0, xs0], z[ys1, xs1]
        link = keep[ys0, xs0] & keep[ys1, xs1]
        link &= np.abs(za - zb) < _tolerance(np.minimum(za, zb), params.jump_mm, params.jump_rel)
        rows.append(idx[ys0, xs0][link])
        cols.append(idx[ys1, xs1][link])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(n, n))
    count, lab = csgraph.connected_components(graph, directed=False)
    labels = np.full((h, w), -1, dtype=np.int64)
    labels[keep] = lab
    return labels, int(count)


def _shift(a: np.ndarray, dy: int, dx: int, fill: float = 0.0) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]`` (``fill`` outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


def _smooth(z: np.ndarray, valid: np.ndarray, r: int) -> np.ndarray:
    """Mean depth over the valid pixels of a (2r+1)^2 window (0 where the pixel itself is invalid)."""
    if r <= 0:
        return z
    ndimage = require("scipy.ndimage", "data")
    num = ndimage.uniform_filter(np.where(valid, z, 0.0), size=2 * r + 1, mode="constant")
    den = ndimage.uniform_filter(valid.astype(np.float64), size=2 * r + 1, mode="constant")
    return np.where(valid, num / np.maximum(den, 1e-9), 0.0)


def _concave(z: np.ndarray, valid: np.ndarray, k: int, params: SegmentParams) -> np.ndarray:
    """``bool [h, w]``: pixels farther than the line through their neighbours ``k`` pixels away on either side
    (in any of 4 directions) by more than ``max(crease_mm, crease_rel * z)``: the far side of depth steps and
    concave creases, where two surfaces (two touching objects, an object and its support) meet."""
    zs = _smooth(z, valid, params.smooth_px)
    inv = np.where(valid, 1.0 / np.maximum(zs, 1e-9), 0.0)
    out = np.zeros_like(valid)
    tol = _tolerance(zs, params.crease_mm, params.crease_rel)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a, b = _shift(inv, dy * k, dx * k), _shift(inv, -dy * k, -dx * k)
        both = valid & (a > 0) & (b > 0)
        z_line = 2.0 / np.where(both, a + b, 1.0)
        out |= both & (zs - z_line > tol)
    return out


def _grow_labels(labels: np.ndarray, z: np.ndarray, allowed: np.ndarray, iters: int, params: SegmentParams) -> np.ndarray:
    """Give unlabelled ``allowed`` pixels the label of a depth-connected 8-neighbour (the closest in depth),
    one ring per iteration; pixels left unreached stay -1."""
    labels = labels.copy()
    for _ in range(iters):
        todo = allowed & (labels < 0)
        if not todo.any():
            break
        best_dz = np.full(z.shape, np.inf)
        new = labels.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                nl = _shift(labels, dy, dx, fill=-1)
                dz = np.abs(_shift(z, dy, dx) - z)
                ok = todo & (nl >= 0) & (dz < _tolerance(z, params.jump_mm, params.jump_rel)) & (dz < best_dz)
                new[ok] = nl[ok]
                best_dz[ok] = dz[ok]
        if (new == labels).all():
            break
        labels = new
    return labels


def _clusters(z: np.ndarray, keep: np.ndarray, K: np.ndarray, params: SegmentParams) -> tuple[np.ndarray, int]:
    """Depth- and crease-separated clusters of the ``keep`` pixels (step 4): ``(labels int [h, w], count)``,
    -1 outside ``keep`` (and on crease pixels no cluster reaches)."""
    z_med = float(np.median(z[keep])) if keep.any() else 1.0
    k = int(np.clip(round(0.5 * (K[0, 0] + K[1, 1]) * params.crease_baseline_mm / z_med), 2, 25))
    cut = _concave(z, z > 0, k, params) & keep
    labels, count = _components(z, keep & ~cut, params)
    if cut.any():
        labels = _grow_labels(labels, z, cut, k + params.smooth_px + 1, params)
    return labels, count


def _disc(radius: int) -> np.ndarray:
    r = int(radius)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= r * r


def _close_holes(mask: np.ndarray, no_depth: np.ndarray, allowed: np.ndarray, radius: int) -> np.ndarray:
    """Add to ``mask`` the pixels without depth (``no_depth``) inside ``allowed`` that a closing with a disc of
    ``radius`` or hole filling puts into it; pixels with depth are never added."""
    ndimage = require("scipy.ndimage", "data")
    pad = radius + 1
    m = np.pad(mask, pad)
    closed = ndimage.binary_closing(m, structure=_disc(radius))[pad:-pad, pad:-pad]
    filled = ndimage.binary_fill_holes(closed | mask)
    return mask | ((closed | filled) & no_depth & allowed)


def _support_plane(pts: np.ndarray, z: np.ndarray, surround: np.ndarray, p: SegmentParams) -> Plane | None:
    """Step 2: the RANSAC plane of the ``surround`` pixels, or ``None`` without a dominant one."""
    if surround.sum() < max(3, p.min_points):
        return None
    tol = _tolerance(z[surround], p.plane_tol_mm, p.plane_tol_rel)
    fit = fit_plane_ransac(pts[surround], tol, p.ransac_iters, np.random.default_rng(p.seed))
    if fit is None or fit[0].inlier_fraction < p.min_plane_inliers:
        return None
    return fit[0]


def _plane_removed(pts: np.ndarray, valid: np.ndarray, plane: Plane | None, params: SegmentParams) -> np.ndarray:
    """``bool [h, w]``: valid pixels on the plane or behind it (nothing when there is no plane)."""
    if plane is None:
        return np.zeros_like(valid)
    dist = pts @ plane.normal + plane.d
    return valid & (dist < _tolerance(pts[..., 2], params.plane_tol_mm, params.plane_tol_rel))


# ------------------------------------------------------------------------------------------------ the segmenter
def _check_inputs(depth_mm: np.ndarray, K: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth_mm)
    if depth.ndim != 2 or depth.dtype.kind not in "fiu":
        raise InputError(f"{name}: depth must be a [H, W] map in mm, got {depth.dtype} {tuple(depth.shape)}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float64)
    from cogpose.data.validation import check_intrinsics

    return depth, check_intrinsics(K, f"{name}: K")


def _finish(obj: np.ndarray, valid: np.ndarray, region: np.ndarray, offset: tuple[int, int], shape: tuple[int, int],
            plane: Plane | None, removed: np.ndarray, clusters: int, prompt: tuple[str, tuple[int, ...]],
            p: SegmentParams) -> Segmentation:
    """Step 6 and the result: close holes of the crop mask ``obj`` within ``region`` and paste it into the image."""
    ys, xs = np.nonzero(region)
    side = min(np.ptp(ys) + 1, np.ptp(xs) + 1)
    closed = _close_holes(obj, ~valid, region, max(p.close_px_min, int(round(p.close_px_frac * side))))
    mask = np.zeros(shape, dtype=bool)
    x0, y0 = offset
    mask[y0:y0 + obj.shape[0], x0:x0 + obj.shape[1]] = closed
    info = {"pixels": int(closed.sum()), "depth_pixels": int(obj.sum()), "plane_removed": int(removed.sum()),
            "clusters": clusters, "holes_closed": int(closed.sum() - obj.sum())}
    return Segmentation(mask=mask, plane=plane, prompt=prompt, info=info)


def segment_box(depth_mm: np.ndarray, K: np.ndarray, box: Sequence[float], params: SegmentParams | None = None,
                name: str = "box") -> Segmentation:
    """Mask of the object inside ``box = (x0, y0, x1, y1)`` (pixels, inclusive) from depth alone.

    Args:
        depth_mm: ``[H, W]`` depth in mm, 0 = missing.
        K: ``[3, 3]`` intrinsics.
        box: the prompt; clipped to the image when it sticks out.
        params: :class:`SegmentParams` (defaults when ``None``).
        name: how errors name the prompt (e.g. ``--query-box``).

    Raises:
        InputError: empty / degenerate box, box off the image, fewer than ``min_points`` pixels with depth in the
            box, or fewer than ``min_points`` left once the supporting plane is removed.
    """
    p = params or SegmentParams()
    depth, K = _check_inputs(depth_mm, K, name)
    H, W = depth.shape
    x0, y0, x1, y1 = check_box(box, (H, W), name)
    label = f"{name} {x0},{y0},{x1},{y1}"
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    n_box = int(np.count_nonzero(depth[y0:y1 + 1, x0:x1 + 1]))
    if n_box < p.min_points:
        raise InputError(f"{label}: no valid depth in the box ({n_box} of {bw * bh} pixels have depth, "
                         f"at least {p.min_points} needed)")
    ring = max(p.ring_min_px, int(round(p.ring_frac * max(bw, bh))))
    ex0, ey0, ex1, ey1 = max(x0 - ring, 0), max(y0 - ring, 0), min(x1 + ring, W - 1), min(y1 + ring, H - 1)
    z = depth[ey0:ey1 + 1, ex0:ex1 + 1]
    pts = _backproject(z, K, ex0, ey0)
    valid = z > 0
    in_box = np.zeros_like(valid)
    in_box[y0 - ey0:y1 - ey0 + 1, x0 - ex0:x1 - ex0 + 1] = True
    plane = _support_plane(pts, z, valid & ~in_box, p)
    removed_all = _plane_removed(pts, valid, plane, p)
    removed = removed_all & in_box
    keep = valid & in_box & ~removed
    if keep.sum() < p.min_points:
        raise InputError(f"{label}: nothing left in the box once the supporting plane is removed "
                         f"({int(keep.sum())} of {n_box} pixels with depth remain; is the box on the table or "
                         "background only?)")
    labels, _ = _clusters(z, valid & ~removed_all, K, p)
    labelled = labels >= 0
    n_labels = int(labels.max()) + 1
    n_in = np.bincount(labels[labelled & in_box], minlength=n_labels).astype(np.float64)
    frac = n_in / np.maximum(np.bincount(labels[labelled], minlength=n_labels), 1)
    best = int(np.argmax(n_in * frac))
    parts = np.nonzero((frac >= p.part_frac) & (n_in >= p.part_size * n_in[best]))[0]
    obj = np.isin(labels, np.union1d(parts, [best])) & in_box
    if obj.sum() < p.min_points:
        raise InputError(f"{label}: the object cluster in the box has only {int(obj.sum())} pixels with depth "
                         f"(at least {p.min_points} needed)")
    return _finish(obj, valid, in_box, (ex0, ey0), (H, W), plane, removed, int(np.count_nonzero(n_in)), ("box", (x0, y0, x1, y1)), p)


def segment_point(depth_mm: np.ndarray, K: np.ndarray, point: Sequence[float], params: SegmentParams | None = None,
                  name: str = "point") -> Segmentation:
    """Mask of the object under pixel ``point = (u, v)`` from depth alone.

    The window searched is ``2 * point_window_mm`` wide at the point's depth; the supporting plane is the dominant
    plane of that window. The mask is the 3D-connected cluster holding the point, so an object touching another
    one at a similar depth may take it along (a box prompt bounds the mask).

    Raises:
        InputError: point off the image, no valid depth within ``point_search_px`` of it, the point on the
            supporting plane itself, or a cluster smaller than ``min_points``.
    """
    p = params or SegmentParams()
    depth, K = _check_inputs(depth_mm, K, name)
    H, W = depth.shape
    u, v = parse_point(point, name)
    label = f"{name} {u},{v}"
    if not (0 <= u < W and 0 <= v < H):
        raise InputError(f"{label}: point lies outside the {W}x{H} image")
    r = p.point_search_px
    sy0, sx0 = max(v - r, 0), max(u - r, 0)
    near = depth[sy0:v + r + 1, sx0:u + r + 1]
    yy, xx = np.nonzero(near > 0)
    if len(yy) == 0:
        raise InputError(f"{label}: no valid depth at the point or within {r} pixels of it")
    k = int(np.argmin((yy + sy0 - v) ** 2 + (xx + sx0 - u) ** 2))
    sv, su = int(yy[k] + sy0), int(xx[k] + sx0)
    half = int(math.ceil(0.5 * (K[0, 0] + K[1, 1]) * p.point_window_mm / depth[sv, su]))
    ex0, ey0, ex1, ey1 = max(su - half, 0), max(sv - half, 0), min(su + half, W - 1), min(sv + half, H - 1)
    z = depth[ey0:ey1 + 1, ex0:ex1 + 1]
    pts = _backproject(z, K, ex0, ey0)
    valid = z > 0
    seed = (sv - ey0, su - ex0)
    plane = _support_plane(pts, z, valid, p)
    removed = _plane_removed(pts, valid, plane, p)
    if removed[seed]:
        raise InputError(f"{label}: the point lies on the supporting plane (table / floor / wall, "
                         f"{100 * plane.inlier_fraction:.0f}% of the surroundings); put it on the object")
    labels, count = _clusters(z, valid & ~removed, K, p)
    if labels[seed] < 0:  # a crease pixel no cluster reached: the nearest labelled pixel of the search radius
        ly, lx = np.nonzero(labels[max(seed[0] - r, 0):seed[0] + r + 1, max(seed[1] - r, 0):seed[1] + r + 1] >= 0)
        if len(ly) == 0:
            raise InputError(f"{label}: no depth cluster under the point once the supporting plane is removed")
        j = int(np.argmin((ly + max(seed[0] - r, 0) - seed[0]) ** 2 + (lx + max(seed[1] - r, 0) - seed[1]) ** 2))
        seed = (int(ly[j] + max(seed[0] - r, 0)), int(lx[j] + max(seed[1] - r, 0)))
    obj = labels == labels[seed]
    if obj.sum() < p.min_points:
        raise InputError(f"{label}: the depth cluster under the point has only {int(obj.sum())} pixels once the "
                         f"supporting plane is removed (at least {p.min_points} needed)")
    ys, xs = np.nonzero(obj)
    extent = np.zeros_like(obj)
    extent[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
    return _finish(obj, valid, extent, (ex0, ey0), (H, W), plane, removed, count, ("point", (u, v)), p)


def segment_depth(depth_mm: np.ndarray, K: np.ndarray, box: Sequence[float] | str | None = None,
                  point: Sequence[float] | str | None = None, params: SegmentParams | None = None,
                  box_name: str = "box", point_name: str = "point") -> Segmentation:
    """Exactly one of ``box`` / ``point`` (numbers or ``"x0,y0,x1,y1"`` / ``"u,v"`` text) -> :class:`Segmentation`."""
    if (box is None) == (point is None):
        raise InputError(f"give exactly one prompt: {box_name} x0,y0,x1,y1 or {point_name} u,v")
    if box is not None:
        return segment_box(depth_mm, K, box, params, name=box_name)
    return segment_point(depth_mm, K, point, params, name=point_name)


def segment_folder(folder: str | Path, box: Sequence[float] | str | None = None,
                   point: Sequence[float] | str | None = None, camera: str | Path | None = None,
                   params: SegmentParams | None = None, box_name: str = "box",
                   point_name: str = "point") -> Segmentation:
    """Segment a view folder (``depth.png`` + a camera file, see :mod:`cogpose.data.camera`; no mask needed).

    ``camera`` overrides the folder's camera file. Exactly one of ``box`` / ``point``.
    """
    from cogpose.data.camera import folder_camera
    from cogpose.data.views import read_depth

    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root}: view folder not found")
    cam = folder_camera(root, camera)
    depth_path = root / "depth.png"
    depth = read_depth(depth_path, cam.depth_scale)
    cam.check_size(depth.shape, str(depth_path))
    return segment_depth(depth, cam.K, box=box, point=point, params=params, box_name=box_name, point_name=point_name)


# ------------------------------------------------------------------------------------------------ measuring
def interior_point(mask: np.ndarray, depth_mm: np.ndarray | None = None) -> tuple[int, int]:
    """``(u, v)`` of the mask pixel farthest from the mask's border (among those with depth, when given)."""
    ndimage = require("scipy.ndimage", "data")
    dist = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
    if depth_mm is not None and (mask & (depth_mm > 0)).any():
        dist = np.where(depth_mm > 0, dist, 0)
    v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(u), int(v)


def bop_prompt_ious(root: Any, prompt: str = "box", params: SegmentParams | None = None,
                    split: str | None = None) -> list[dict]:
    """Segment every annotated instance of a BOP dataset from a GT prompt and score it against the visible mask.

    ``prompt="box"``: ``bbox_visib`` of ``scene_gt_info.json`` (``[x, y, w, h]`` -> ``x, y, x + w, y + h``);
    ``prompt="point"``: the :func:`interior_point` of ``mask_visib``. The truth is ``mask_visib``. ``root`` is a
    dataset folder or a :class:`~cogpose.data.bop.BopDataset`; instances with an empty visible mask are skipped.

    Returns one dict per instance: ``scene_id, im_id, gt_id, obj_id, prompt, iou`` (0 when the segmenter raised,
    with the message in ``error``), ``pixels`` (mask) and ``gt_pixels``.
    """
    from cogpose.data.bop import BopDataset
    from cogpose.data.detections import mask_iou

    if prompt not in ("box", "point"):
        raise InputError(f"prompt {prompt!r}: expected 'box' or 'point'")
    ds = root if isinstance(root, BopDataset) else BopDataset(root, split=split)
    rows = []
    for s in ds.scene_ids:
        for im in ds.image_ids(s):
            K, _ = ds.camera(s, im)
            depth = ds.load_depth(s, im)
            info = ds.gt_info(s, im)
            for inst in ds.instances_in_image(s, im):
                gt = ds.load_mask(s, im, inst.gt_id, visib=True)
                x, y, w, h = (int(v) for v in info[inst.gt_id]["bbox_visib"])
                if not gt.any() or w <= 0 or h <= 0:
                    continue
                where = (x, y, x + w, y + h) if prompt == "box" else interior_point(gt, depth)
                row = {"scene_id": s, "im_id": im, "gt_id": inst.gt_id, "obj_id": inst.obj_id,
                       "prompt": list(where), "gt_pixels": int(gt.sum())}
                try:
                    seg = (segment_box if prompt == "box" else segment_point)(depth, K, where, params)
                    row.update(iou=mask_iou(seg.mask, gt), pixels=int(seg.mask.sum()))
                except InputError as exc:
                    row.update(iou=0.0, pixels=0, error=str(exc))
                rows.append(row)
    return rows
