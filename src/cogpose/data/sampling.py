"""From an RGB-D view to network inputs: sampled points, FPS subset, image crop and pixel coordinates.

Paper Sec. 4.1: 1024 randomly sampled points per cloud for the fine phase and 256 points by farthest point
sampling for the coarse phase. As in SAM-6D's pose model the coarse points are a subset of the fine ones
(FPS over the 1024 sampled points), so both phases index one cloud. The image crop follows SAM-6D: a square
box around the mask, enlarged by ``pad``, resized to ``size`` (224 = 16 x 14, a multiple of the ViT patch).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.geometry.pointcloud import backproject, farthest_point_sample, random_subsample

__all__ = ["PointSet", "prepare_points", "crop_around_mask", "make_pair_sample", "MIN_POINTS"]

#: minimum number of valid depth points inside a mask (below this a view is rejected)
MIN_POINTS = 32


class PointSet(NamedTuple):
    points: np.ndarray  # [n_fine, 3] float32 mm, camera frame
    uv: np.ndarray  # [n_fine, 2] int64 pixel (u, v)
    valid: np.ndarray  # [n_fine] bool (False on padding)
    coarse_idx: np.ndarray  # [n_coarse] int64 indices into the fine set (FPS)


def prepare_points(
    depth_mm: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray,
    n_fine: int = 1024,
    n_coarse: int = 256,
    generator: torch.Generator | None = None,
    name: str = "view",
) -> PointSet:
    """Back-project the masked depth, sample ``n_fine`` points at random and ``n_coarse`` of them by FPS.

    Raises :class:`InputError` (naming ``name``) when fewer than :data:`MIN_POINTS` valid points exist.
    """
    pts, uv = backproject(depth_mm, K, mask)
    if pts.shape[0] < MIN_POINTS:
        raise InputError(
            f"{name}: only {pts.shape[0]} valid depth points inside the mask (need at least {MIN_POINTS})"
        )
    sub = random_subsample(torch.from_numpy(pts), n_fine, generator=generator)
    coarse = farthest_point_sample(sub.points, n_coarse, valid=sub.valid)
    idx = sub.idx.numpy()
    return PointSet(sub.points.numpy(), uv[idx], sub.valid.numpy(), coarse.numpy())


def crop_around_mask(
    rgb: np.ndarray, mask: np.ndarray, uv: np.ndarray, size: int = 224, pad: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Square crop around the mask's bounding box (enlarged by ``pad`` on each side), resized to ``size``.

    Args:
        rgb: ``[H, W, 3]`` uint8. mask: ``[H, W]`` bool. uv: ``[N, 2]`` pixel coordinates (u, v).

    Returns:
        ``crop [size, size, 3]`` uint8 and ``uv_crop [N, 2]`` float32: the points' pixel centres in crop pixel
        coordinates (pixel centres at integers, as everywhere in cogpose). Pixels outside the image are black.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"rgb: expected [H, W, 3], got shape {rgb.shape}")
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise InputError("mask: empty (no object pixels)")
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0) * (1 + 2 * pad)
    side = max(side, 8.0)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    left, top = cx - side / 2.0, cy - side / 2.0
    scale = size / side
    # affine map crop pixel centre (i, j) -> source coordinate: src = (i + 0.5) / scale + left - 0.5
    jj = (np.arange(size) + 0.5) / scale + left - 0.5
    ii = (np.arange(size) + 0.5) / scale + top - 0.5
    H, W = rgb.shape[:2]
    src_x = np.rint(jj).astype(np.int64)
    src_y = np.rint(ii).astype(np.int64)
    inside_x = (src_x >= 0) & (src_x < W)
    inside_y = (src_y >= 0) & (src_y < H)
    crop = np.zeros((size, size, 3), dtype=np.uint8)
    sub = rgb[np.clip(src_y, 0, H - 1)][:, np.clip(src_x, 0, W - 1)]
    keep = inside_y[:, None] & inside_x[None, :]
    crop[keep] = sub[keep]
    if size < side:  # downsampling: area-average for less aliasing (cheap box filter via cv2 if present)
        try:
            import cv2

            l, t = int(np.floor(left)), int(np.floor(top))
            s = int(np.ceil(side)) + 1
            padded = np.zeros((s, s, 3), dtype=np.uint8)
            ys0, xs0 = max(t, 0), max(l, 0)
            ys1, xs1 = min(t + s, H), min(l + s, W)
            if ys1 > ys0 and xs1 > xs0:
                padded[ys0 - t : ys1 - t, xs0 - l : xs1 - l] = rgb[ys0:ys1, xs0:xs1]
            M = np.array([[scale, 0, (l - left) * scale + 0.5 * scale - 0.5], [0, scale, (t - top) * scale + 0.5 * scale - 0.5]])
            crop = cv2.warpAffine(padded, M, (size, size), flags=cv2.INTER_AREA)
        except ImportError:
            pass
    uvf = np.asarray(uv, dtype=np.float64)
    uv_crop = np.stack([(uvf[:, 0] - left + 0.5) * scale - 0.5, (uvf[:, 1] - top + 0.5) * scale - 0.5], -1)
    return crop, uv_crop.astype(np.float32)


def make_pair_sample(
    query,
    reference,
    n_fine: int = 1024,
    n_coarse: int = 256,
    image_size: int = 224,
    generator: torch.Generator | None = None,
    reference_generator: torch.Generator | None = None,
) -> dict:
    """Build the (unbatched) pair dict consumed by the model from two :class:`~cogpose.data.views.RGBDView`.

    ``generator`` draws both views' points (the query's first); with ``reference_generator`` the reference's are
    drawn by that one instead, so that a reference is sampled alike whatever the query (its per-reference caches).

    Keys for side ``s`` in ``("q", "r")``: ``{s}_points [n,3]`` float32 mm, ``{s}_valid [n]`` bool,
    ``{s}_coarse_idx [n_coarse]`` int64, ``{s}_image [S,S,3]`` uint8, ``{s}_uv [n,2]`` float32 crop coords;
    plus ``T_q_r [4,4]`` (GT reference camera -> query camera when both views have a GT pose of the same
    object, identity otherwise), ``has_gt`` and ``obj_id``.
    """
    out: dict = {}
    for s, view, nm in (("q", query, "query"), ("r", reference, "reference")):
        gen = reference_generator if s == "r" and reference_generator is not None else generator
        ps = prepare_points(view.depth, view.K, view.mask, n_fine, n_coarse, generator=gen, name=view.name or nm)
        crop, uv_crop = crop_around_mask(view.rgb, view.mask, ps.uv, size=image_size)
        out[f"{s}_points"] = torch.from_numpy(ps.points)
        out[f"{s}_valid"] = torch.from_numpy(ps.valid)
        out[f"{s}_coarse_idx"] = torch.from_numpy(ps.coarse_idx)
        out[f"{s}_image"] = torch.from_numpy(np.ascontiguousarray(crop))
        out[f"{s}_uv"] = torch.from_numpy(uv_crop)
        out[f"{s}_pix"] = torch.from_numpy(ps.uv)
    has_gt = query.pose is not None and reference.pose is not None
    if has_gt:
        from cogpose.geometry.transforms import compose, invert

        T = compose(np.asarray(query.pose, dtype=np.float64), invert(np.asarray(reference.pose, dtype=np.float64)))
    else:
        T = np.eye(4)
    out["T_q_r"] = torch.from_numpy(T.astype(np.float32))
    out["has_gt"] = torch.tensor(bool(has_gt))
    out["obj_id"] = torch.tensor(int(query.obj_id if query.obj_id is not None else -1), dtype=torch.int64)
    return out
