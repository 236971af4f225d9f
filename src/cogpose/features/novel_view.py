"""Novel views of the reference: re-render its RGB-D at other viewpoints, describe them, keep the one that matches.

Two views far apart see their shared surface from directions tens of degrees apart (and rolled): the image
backbones describe one surface point differently in each. The reference is an RGB-D image, so it can be *seen
again* from elsewhere: its masked pixels, back-projected with their colours and depth normals, are splatted into
a virtual camera turned about the object's centroid (:func:`splat_points`, a z-buffer with back faces culled and
small holes filled), and the backbone describes the reference's points in that rendering. A query taken near
that viewpoint then meets descriptors computed from a similar image. Measured on the feature yardstick
(docs/FEATURES.md, "Novel views of the reference (candidate f)"): with the GT relative pose the rendered reference
raises the nearest-neighbour inlier share at 90-180 deg far more than any other candidate; without it,
:class:`NovelViewSearch` renders a fixed grid of viewpoints (tilts about axes in the image plane x quarter-turn
rolls) and chooses per pair the one whose mutual nearest neighbours to the query agree on one rigid motion (the
RANSAC consensus of :class:`cogpose.features.inplane.InPlaneSearch`).

The reference's candidates are described once and serve every query (a single reference, many frames); per
query the cost is one backbone pass and the choice. Both views are described with the background blacked out
(the query's mask is an input): a rendering has no background, and a view described with one would not meet it.

The same idea as rendering templates from several viewpoints (SAM-6D's and FoundationPose's template and pose
hypotheses), with the reference's own RGB-D in place of a CAD model.

Shapes: reference points ``M``, query points ``N``, candidates ``C``, features ``D``; images ``[H, W, 3]`` uint8,
depth ``[H, W]`` mm; poses ``x_target = R @ x_source + t`` (the package convention, :mod:`cogpose.geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from cogpose.errors import InputError
from cogpose.features.inplane import InPlaneSearch, RotatedBackbone
from cogpose.geometry.pointcloud import project, robust_extent
from cogpose.geometry.transforms import axis_angle_to_matrix, invert_rt, make_transform

__all__ = ["depth_normals", "splat_points", "viewpoint_rotations", "masked_crop_features", "NovelViews", "NovelViewSearch"]


def depth_normals(depth: np.ndarray | torch.Tensor, K: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Unit normals ``[H, W, 3]`` (camera frame, facing the camera) of a depth map ``[H, W]`` (mm) with
    intrinsics ``K [3, 3]``, from central differences of the back-projected points (zero where a neighbour is
    missing)."""
    d = torch.as_tensor(np.asarray(depth) if not torch.is_tensor(depth) else depth, dtype=torch.float64)
    if d.ndim != 2:
        raise InputError(f"depth: expected [H, W], got {tuple(d.shape)}")
    Kt = torch.as_tensor(np.asarray(K) if not torch.is_tensor(K) else K, dtype=torch.float64)
    H, W = d.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    ok = torch.isfinite(d) & (d > 0)
    z = torch.where(ok, d, torch.zeros_like(d))
    X = torch.stack([(u - Kt[0, 2]) * z / Kt[0, 0], (v - Kt[1, 2]) * z / Kt[1, 1], z], -1)
    dx, dy = torch.zeros_like(X), torch.zeros_like(X)
    dx[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dy[1:-1] = X[2:] - X[:-2]
    both = torch.zeros_like(ok)
    both[1:-1, 1:-1] = ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & ok[1:-1, 1:-1]
    n = torch.linalg.cross(dx, dy)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where(((n * X).sum(-1) > 0)[..., None], -n, n)  # face the camera
    return torch.where(both[..., None], n, torch.zeros_like(n)).float()


def splat_points(points: torch.Tensor, colours: torch.Tensor, normals: torch.Tensor, T: torch.Tensor,
                 K: torch.Tensor, size_hw: tuple[int, int], cull: float = 0.05, close: int = 2,
                 window: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render coloured points seen by one camera into another: a z-buffer of 2 x 2-pixel splats.

    Args:
        points: ``[P, 3]`` mm in the source camera; colours ``[P, 3]`` uint8; normals ``[P, 3]`` unit, source
            camera (zero: unknown, kept).
        T: ``[4, 4]`` source camera -> target camera. K: ``[3, 3]`` target intrinsics; size_hw: ``(H, W)``.
        cull: points whose normal faces away from the target camera (cosine with the ray to it below this) are
            left out: the back of a surface the source saw from the front.
        close: holes up to about ``2 close`` pixels inside the splatted footprint (a morphological closing) are
            filled with the mean of their filled neighbours.
        window: render only the splats' bounding box grown by the closing's and the filling's reach, then place it
            in the frame: every step is local, so the image is the whole frame's, at a tenth of the pixels for an
            object's footprint (False: the whole frame, the reference the tests compare with).

    Returns:
        ``rgb [H, W, 3]`` uint8 (black outside), ``depth [H, W]`` float32 mm (``inf`` outside) and ``mask [H, W]``
        bool (the closed footprint).
    """
    if points.ndim != 2 or points.shape[-1] != 3 or colours.shape != points.shape or normals.shape != points.shape:
        raise InputError(f"splat_points: points / colours / normals must be [P, 3] alike, got {tuple(points.shape)}, "
                         f"{tuple(colours.shape)}, {tuple(normals.shape)}")  # fmt: skip
    if T.shape != (4, 4) or K.shape != (3, 3):
        raise InputError(f"splat_points: T must be [4, 4] and K [3, 3], got {tuple(T.shape)} and {tuple(K.shape)}")
    H, W = int(size_hw[0]), int(size_hw[1])
    T, K = T.double(), K.double()
    X = points.double() @ T[:3, :3].T + T[:3, 3]
    n = normals.double() @ T[:3, :3].T
    facing = (n * -X).sum(-1) / X.norm(dim=-1).clamp_min(1e-9)
    keep = (X[:, 2] > 1e-6) & ((facing > cull) | (normals.abs().sum(-1) == 0))
    X, col = X[keep], colours[keep]
    z = X[:, 2]
    u = K[0, 0] * X[:, 0] / z + K[0, 2]
    v = K[1, 1] * X[:, 1] / z + K[1, 2]
    ui, vi = torch.floor(u).long(), torch.floor(v).long()
    rgb = torch.zeros(H, W, 3, dtype=torch.uint8)
    depth = torch.full((H, W), float("inf"))
    m = torch.zeros(H, W, dtype=torch.bool)
    u0, v0, u1, v1 = 0, 0, W - 1, H - 1
    if window:
        reach = (ui >= -1) & (ui < W) & (vi >= -1) & (vi < H)  # splats that reach the frame
        if not bool(reach.any()):
            return rgb, depth, m
        grow = 6 * close + 2  # the closing's dilation and erosion (2 close), the filling's 4 close steps, a margin
        u0, v0 = max(int(ui[reach].min()) - grow, 0), max(int(vi[reach].min()) - grow, 0)
        u1, v1 = min(int(ui[reach].max()) + 1 + grow, W - 1), min(int(vi[reach].max()) + 1 + grow, H - 1)
    sub = _splat_pixels(ui - u0, vi - v0, z, col, (v1 - v0 + 1, u1 - u0 + 1), close)
    rgb[v0 : v1 + 1, u0 : u1 + 1], depth[v0 : v1 + 1, u0 : u1 + 1], m[v0 : v1 + 1, u0 : u1 + 1] = sub
    return rgb, depth, m


def _splat_pixels(ui: torch.Tensor, vi: torch.Tensor, z: torch.Tensor, col: torch.Tensor, size_hw: tuple[int, int],
                  close: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`splat_points`'s z-buffer of 2 x 2 splats at pixels ``(ui, vi) [P]`` (their top-left corners) with
    depths ``z [P]`` and colours ``col [P, 3]`` into an ``(H, W)`` image, and its hole filling."""
    H, W = size_hw
    lin, zs, cs = [], [], []
    for du in (0, 1):
        for dv in (0, 1):
            a, b = ui + du, vi + dv
            ok = (a >= 0) & (a < W) & (b >= 0) & (b < H)
            lin.append(b[ok] * W + a[ok])
            zs.append(z[ok])
            cs.append(col[ok])
    lin_t, z_t, c_t = torch.cat(lin), torch.cat(zs).float(), torch.cat(cs)
    depth = torch.full((H * W,), float("inf"))
    if len(lin_t):
        depth.scatter_reduce_(0, lin_t, z_t, reduce="amin")
    front = z_t <= depth[lin_t]  # the nearest splats of each pixel
    # one of them per pixel, the first in splat order (deterministic: an indexed write with repeated indices is not)
    first = torch.full((H * W,), len(lin_t), dtype=torch.long)
    first.scatter_reduce_(0, lin_t[front], torch.nonzero(front)[:, 0], reduce="amin")
    hit = first < len(lin_t)
    rgb = torch.zeros(H * W, 3, dtype=torch.float32)
    rgb[hit] = c_t[first[hit]].float()
    m = torch.isfinite(depth).reshape(H, W)
    rgb, depth = rgb.reshape(H, W, 3), depth.reshape(H, W)
    if close > 0 and bool(m.any()):
        k = 2 * close + 1
        mf = m.float()[None, None]
        closed = (-F.max_pool2d(-F.max_pool2d(mf, k, 1, close), k, 1, close))[0, 0] > 0.5
        hole = closed & ~m
        filled = m.clone()
        img = torch.cat([rgb, torch.where(m, depth, torch.zeros_like(depth))[..., None]], -1).permute(2, 0, 1)[None]
        for _ in range(4 * close):  # normalised convolution: each hole pixel the mean of its filled neighbours
            if not bool((hole & ~filled).any()):
                break
            w = F.avg_pool2d(filled.float()[None, None], 3, 1, 1)
            avg = F.avg_pool2d(img * filled.float()[None, None], 3, 1, 1) / w.clamp_min(1e-9)
            new = hole & ~filled & (w[0, 0] > 0)
            img = torch.where(new[None, None], avg, img)
            filled = filled | new
        rgb = img[0, :3].permute(1, 2, 0)
        depth = torch.where(filled & ~m, img[0, 3], depth)
        m = filled & closed | m
        depth = torch.where(m, depth, torch.full_like(depth, float("inf")))
    rgb = torch.where(m[..., None], rgb, torch.zeros_like(rgb))
    return rgb.round().clamp(0, 255).to(torch.uint8), depth, m


def _rot(axis: int, angle: float) -> torch.Tensor:
    """The rotation ``[3, 3]`` float64 by ``angle`` (rad) about the camera's ``axis`` (0: x, 2: z)."""
    v = torch.zeros(3, dtype=torch.float64)
    v[axis] = angle
    return axis_angle_to_matrix(v)


def viewpoint_rotations(tilts: tuple[float, ...] = (40.0, 80.0), azimuths: int = 8) -> torch.Tensor:
    """The grid of virtual viewpoints ``[V, 3, 3]`` (float64; the identity first): for each tilt (deg) and each
    of ``azimuths`` directions in the image plane, the rotation by the tilt about that in-plane axis,
    ``Rz(a) Rx(tilt) Rz(-a)`` (camera frame: x right, y down, z forward). A rotation ``Rv`` moves the object
    about its centroid ``c`` as ``x -> Rv (x - c) + c``, i.e. the camera the other way."""
    if azimuths < 1:
        raise InputError(f"azimuths: must be >= 1, got {azimuths}")
    out = [torch.eye(3, dtype=torch.float64)]
    for t in tilts:
        if not 0 < float(t) <= 180:
            raise InputError(f"tilts: each must be in (0, 180] deg, got {t}")
        for j in range(azimuths):
            a = 2 * math.pi * j / azimuths
            out.append(_rot(2, a) @ _rot(0, math.radians(float(t))) @ _rot(2, -a))
    return torch.stack(out)


class NovelViews(NamedTuple):
    """The reference described at every candidate viewpoint (:meth:`NovelViewSearch.describe_reference`).

    Attributes:
        feats: ``[C, M, D]`` the reference points' features in each candidate rendering (candidate 0: the
            reference itself, its background blacked out).
        unit: ``feats`` normalised (the choice's cosines; computed once for all queries).
        visible: ``[C, M]`` bool, the points the candidate's camera sees (all of candidate 0's).
        rotations: ``[C, 3, 3]`` reference camera -> the candidate's (rolled) camera, about the centroid.
        cloud: the reference's splatted cloud (:meth:`NovelViewSearch.cloud`), for a rendering per query
            (:meth:`NovelViewSearch.refine_choice`); None: computed again there.
        sample: ``[m]`` the reference points the prefilter's cosines reach (``prefilter_ref_points``), with
            ``sample_unit [C, m, D]`` / ``sample_visible [C, m]``: ``unit`` / ``visible`` there, contiguous, made
            once for all queries; None: the prefilter reaches every point.
    """

    feats: torch.Tensor
    unit: torch.Tensor
    visible: torch.Tensor
    rotations: torch.Tensor
    cloud: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
    sample: torch.Tensor | None = None
    sample_unit: torch.Tensor | None = None
    sample_visible: torch.Tensor | None = None


def masked_crop_features(backbone: torch.nn.Module, rgb: np.ndarray | torch.Tensor, mask: np.ndarray | torch.Tensor,
                         uv: np.ndarray | torch.Tensor, image_size: int = 224,
                         thetas: tuple[float, ...] = (0.0,)) -> torch.Tensor:
    """``backbone``'s features ``[len(thetas), N, D]`` of the points at pixels ``uv [N, 2]`` (full image) of
    ``rgb [H, W, 3]`` with everything outside ``mask [H, W]`` black, in the mask's square crop
    (:func:`cogpose.data.sampling.crop_around_mask`) rotated by each of ``thetas`` (rad,
    :class:`cogpose.features.inplane.RotatedBackbone`)."""
    from cogpose.data.sampling import crop_around_mask

    rgb_np = rgb.numpy() if torch.is_tensor(rgb) else np.asarray(rgb)
    mask_np = (mask.numpy() if torch.is_tensor(mask) else np.asarray(mask)).astype(bool)
    uv_np = uv.numpy() if torch.is_tensor(uv) else np.asarray(uv)
    crop, uvc = crop_around_mask(rgb_np * mask_np[..., None].astype(rgb_np.dtype), mask_np, uv_np, size=int(image_size))
    img, pix = torch.from_numpy(crop)[None], torch.from_numpy(np.asarray(uvc, dtype=np.float32))[None]
    dev = next((p.device for p in backbone.parameters()), torch.device("cpu"))
    img, pix = img.to(dev), pix.to(dev)
    with torch.no_grad():
        return torch.stack([RotatedBackbone(backbone, th)(img, pix)[0].float().cpu() for th in thetas])


@dataclass
class NovelViewSearch:
    """Describe the reference at a grid of virtual viewpoints x rolls; per query keep the one that matches.

    Args:
        tilts: tilt angles (deg) of the virtual viewpoints (:func:`viewpoint_rotations`); measured: tilts above
            80 deg see mostly the culled back of the reference's surface and were never chosen.
        azimuths: in-plane axes per tilt.
        rolls: quarter-turn rolls of each rendering (1, 2 or 4; exact, ``torch.rot90``).
        iters, inlier_frac: the choice's RANSAC (:class:`cogpose.features.inplane.InPlaneSearch`).
        prefilter: only the candidates with the highest mean best cosine to the query (this many) get the
            RANSAC (0: all); measured to keep the choice's quality at a fraction of its cost.
        prefilter_points: the cosine of the prefilter over this many of the query's points (a seeded draw;
            0: all of them).
        prefilter_ref_points: and its best cosine over this many of the reference's points (a seeded draw, the
            same for every candidate; 0: all of them, the default). 256: a quarter of the product's cost, and on
            the feature yardstick a better choice at 120-180 deg on four draws of four, but on the pose yardstick
            (the network alone with the robust solve) 184 against 189 of 372 pairs (p 0.18), so not the default
            (docs/FEATURES.md, "A sampled prefilter").
        choice_points: the RANSAC's mutual nearest neighbours from this many of the query's points (a seeded
            draw; 0: all of them): the consensus needs a sample, not every point.
        image_size: the crops' side (pixels), as the view cache's.
        visible_tol: a reference point is visible in a rendering when its depth is within this share of the
            cloud's size (or 5 mm) of the z-buffer's.
        min_visible: candidates seeing fewer of the reference's points are left out.
        refine: per query, also render the reference by the query's own camera under the chosen candidate's
            RANSAC motion and keep that rendering when its consensus is larger (:meth:`refine_choice`; one more
            rendering and backbone pass per query).
        seed: the RANSAC draws' seed (deterministic).
    """

    tilts: tuple[float, ...] = (40.0, 80.0)
    azimuths: int = 8
    rolls: int = 4
    iters: int = 300
    inlier_frac: float = 0.05
    prefilter: int = 4
    prefilter_points: int = 64
    prefilter_ref_points: int = 0
    choice_points: int = 512
    image_size: int = 224
    visible_tol: float = 0.03
    min_visible: int = 16
    refine: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rolls not in (1, 2, 4):
            raise InputError(f"novel views rolls: must be 1, 2 or 4 (exact quarter turns), got {self.rolls}")
        for name in ("prefilter", "prefilter_points", "prefilter_ref_points", "choice_points"):
            if getattr(self, name) < 0:
                raise InputError(f"novel views {name}: must be >= 0, got {getattr(self, name)}")
        self._ransac = InPlaneSearch(angles=1, iters=self.iters, inlier_frac=self.inlier_frac, seed=self.seed)

    @property
    def thetas(self) -> tuple[float, ...]:
        return tuple(2 * math.pi * k / self.rolls for k in range(self.rolls))

    def describe_query(self, backbone: torch.nn.Module, view: Any, uv: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The query points' features ``[N, D]`` (pixels ``uv [N, 2]`` of ``view``: ``rgb, mask``), background
        blacked out as the renderings'."""
        return masked_crop_features(backbone, view.rgb, view.mask, uv, self.image_size)[0]

    def describe_at(self, backbone: torch.nn.Module, view: Any, points: torch.Tensor, valid: torch.Tensor,
                    T: torch.Tensor, K: torch.Tensor | None = None, size_hw: tuple[int, int] | None = None,
                    thetas: tuple[float, ...] = (0.0,), cloud: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The reference ``view`` rendered by the camera ``T [4, 4]`` (reference camera -> it; ``K`` / ``size_hw``:
        its intrinsics and image size, default the reference's) and its ``points [M, 3]`` described there:
        ``(feats [len(thetas), M, D], visible [M])``, or None when the rendering sees too little of them.
        ``cloud``: :meth:`cloud` of the view when already computed."""
        pts_all, colours, normals = self.cloud(view) if cloud is None else cloud
        K = torch.as_tensor(np.asarray(view.K), dtype=torch.float64) if K is None else torch.as_tensor(K).double()
        H, W = np.asarray(view.depth).shape if size_hw is None else size_hw
        T = torch.as_tensor(T).double()
        P = points.double().cpu()
        size = robust_extent(P[valid])
        img, zbuf, m = splat_points(pts_all, colours, normals, T, K, (H, W))
        X = P @ T[:3, :3].T + T[:3, 3]
        uv = project(X, K)
        u, v = uv[:, 0], uv[:, 1]
        ui, vi = u.round().long().clamp(0, W - 1), v.round().long().clamp(0, H - 1)
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        tol = max(self.visible_tol * size, 5.0)
        seen = valid & inside & m[vi, ui] & ((zbuf[vi, ui].double() - X[:, 2]).abs() < tol)
        if int(m.sum()) < 50 or int(seen.sum()) < self.min_visible:
            return None
        f = masked_crop_features(backbone, img, m, uv.float(), self.image_size, thetas)
        return f, seen

    @staticmethod
    def cloud(view: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every masked pixel of ``view`` (``rgb, depth, K, mask``) as a point: ``(points [P, 3] mm, colours [P, 3]
        uint8, normals [P, 3])``, what :func:`splat_points` renders."""
        from cogpose.geometry.pointcloud import backproject

        pts_all, uv_all = backproject(np.asarray(view.depth), np.asarray(view.K), np.asarray(view.mask))
        colours = torch.from_numpy(np.asarray(view.rgb)[uv_all[:, 1], uv_all[:, 0]])  # fancy indexing: a copy
        pts_all, uv_all = torch.from_numpy(pts_all), torch.from_numpy(uv_all)
        normals = depth_normals(view.depth, view.K)[uv_all[:, 1], uv_all[:, 0]]
        return pts_all, colours, normals

    def describe_reference(self, backbone: torch.nn.Module, view: Any, points: torch.Tensor,
                           uv: np.ndarray | torch.Tensor, valid: torch.Tensor | None = None) -> NovelViews:
        """Every candidate rendering of the reference ``view`` (``rgb, depth, K, mask``) and its points'
        features.

        Args:
            points: ``[M, 3]`` the reference points to describe (mm, its camera; e.g. the view cache's sample);
                uv ``[M, 2]`` their pixels in ``view``; valid ``[M]`` bool (padding: False).
        """
        M = points.shape[0]
        if points.ndim != 2 or points.shape[-1] != 3 or len(uv) != M:
            raise InputError(f"describe_reference: points [M, 3] and uv [M, 2] expected, got {tuple(points.shape)} "
                             f"and {len(uv)} pixels")  # fmt: skip
        valid = torch.ones(M, dtype=torch.bool) if valid is None else valid.bool().cpu()
        if int(valid.sum()) < 3:
            raise InputError("describe_reference: fewer than 3 valid reference points")
        cloud = self.cloud(view)
        c = points.double().cpu()[valid].mean(0)
        feats, vis, rots = [], [], []
        for i, Rv in enumerate(viewpoint_rotations(self.tilts, self.azimuths)):
            if i == 0:
                f, seen = masked_crop_features(backbone, view.rgb, view.mask, uv, self.image_size, self.thetas), valid
            else:
                T = make_transform(Rv, c - Rv @ c)  # the object turned about its centroid
                got = self.describe_at(backbone, view, points, valid, T, thetas=self.thetas, cloud=cloud)
                if got is None:
                    continue
                f, seen = got
            for k, th in enumerate(self.thetas):
                feats.append(f[k])
                vis.append(seen)
                rots.append(_rot(2, th) @ Rv)
        feats_t, vis_t = torch.stack(feats), torch.stack(vis)
        unit = F.normalize(feats_t, dim=-1)
        sample = sample_unit = sample_visible = None
        if 0 < self.prefilter_ref_points < M:
            sample = self._ref_sample(M)
            sample_unit, sample_visible = unit[:, sample].contiguous(), vis_t[:, sample].contiguous()
        return NovelViews(feats_t, unit, vis_t, torch.stack(rots), cloud, sample, sample_unit, sample_visible)

    def choose(self, q_feats: torch.Tensor, q_points: torch.Tensor, views: NovelViews,
               r_points: torch.Tensor, motions: dict | None = None) -> tuple[int, torch.Tensor]:
        """The candidate whose features' mutual nearest neighbours to the query agree most on one rigid motion.

        Args:
            q_feats: ``[N, D]``, q_points ``[N, 3]`` the query's valid points; views: the reference's
                (:meth:`describe_reference`); r_points ``[M, 3]`` its points (only visible ones are matched).
            motions: a dict to fill with each tried candidate's best motion (query -> reference, or None), the
                one :meth:`refine_choice` starts from: given there, it is not computed twice.

        Returns:
            ``(index, support [C])``: the chosen candidate and each one's RANSAC consensus (-1: not tried).
        """
        C = views.feats.shape[0]
        if q_feats.shape[0] != q_points.shape[0] or views.feats.shape[1] != r_points.shape[0]:
            raise InputError(f"novel views choose: q_feats {tuple(q_feats.shape)} / q_points "
                             f"{tuple(q_points.shape)} and feats {tuple(views.feats.shape)} / r_points "
                             f"{tuple(r_points.shape)} disagree")  # fmt: skip
        fq, fr, vis = F.normalize(q_feats.float(), dim=-1), views.unit, views.visible
        if self.prefilter and self.prefilter < C:
            few = fq[self._sample(len(fq)).to(fq.device)[: self.prefilter_points]] if self.prefilter_points else fq
            pf, pvis = fr, vis
            if 0 < self.prefilter_ref_points < fr.shape[1]:  # the reference's sampled points
                sample = self._ref_sample(fr.shape[1]).to(fr.device)
                if views.sample is not None and torch.equal(views.sample.to(fr.device), sample):
                    pf, pvis = views.sample_unit, views.sample_visible  # made once by describe_reference
                else:  # views described by another search: the same draw, made here
                    pf, pvis = fr[:, sample], vis[:, sample]
            # [n, C, m]: one product, the reduction over the reference's points along the contiguous last axis
            cos = (few @ pf.reshape(-1, pf.shape[-1]).T).reshape(few.shape[0], C, -1)
            best_cos = cos.masked_fill_(~pvis[None], -2.0).amax(-1).mean(0)  # [C] mean best cosine
            tried = torch.argsort(best_cos, descending=True)[: self.prefilter]
        else:
            tried = torch.arange(C)
        support = torch.full((C,), -1, dtype=torch.long)
        for c in tried.tolist():
            n, motion = self._consensus(fq, q_points, fr[c], vis[c], r_points, vis[0], motion=motions is not None)
            support[c] = n
            if motions is not None:
                motions[c] = motion
        return int(support.argmax()), support  # ties: the earliest candidate (the reference itself first)

    def _ref_sample(self, m: int) -> torch.Tensor:
        """The prefilter's sorted seeded sample of ``prefilter_ref_points`` of the reference's ``m`` points."""
        return torch.sort(self._sample(m)[: self.prefilter_ref_points]).values

    def _sample(self, n: int) -> torch.Tensor:
        """The seeded draw of the query's ``n`` points (its prefixes are the prefilter's and the choice's samples)."""
        return torch.randperm(n, generator=torch.Generator().manual_seed(self.seed))

    def _consensus(self, fq: torch.Tensor, q_points: torch.Tensor, fr: torch.Tensor, seen: torch.Tensor,
                   r_points: torch.Tensor, r_valid: torch.Tensor, motion: bool = False):
        """``(consensus, motion)`` of unit query features ``fq [N, D]`` against the reference's ``fr [M, D]`` at
        its ``seen`` points: the RANSAC consensus of the mutual nearest neighbours from the seeded sample of
        ``choice_points`` query points, and with ``motion`` the best draw's pose re-fitted on its inliers
        (:meth:`cogpose.features.inplane.InPlaneSearch.motion`: query -> reference; None otherwise)."""
        order = self._sample(len(fq)).to(fq.device)
        sel = order[: self.choice_points] if 0 < self.choice_points < len(fq) else order
        pq, pr = q_points.float()[sel], r_points.float()
        size = robust_extent(pr[r_valid])  # the mask's stray background points would inflate a plain extent
        idx = torch.nonzero(seen)[:, 0]
        m = self._ransac.mutual_matches(fq[sel], fr[idx])
        gen = torch.Generator().manual_seed(self.seed)
        if motion:
            return self._ransac.motion(pq, pr[idx], m, self.inlier_frac * size, gen)
        return self._ransac.consensus(pq, pr[idx], m, self.inlier_frac * size, gen), None

    def refine_choice(self, backbone: torch.nn.Module, reference: Any, query: Any, q_feats: torch.Tensor,
                      q_points: torch.Tensor, views: NovelViews, r_points: torch.Tensor, index: int,
                      support: torch.Tensor, motions: dict | None = None) -> tuple[torch.Tensor, bool]:
        """The reference rendered by the ``query`` view's camera (its ``K`` and image size) under the motion the
        chosen candidate ``index``'s matches agree on, when its matches agree more (a larger consensus than
        ``support[index]``): ``(features [M, D], refined)``; else :meth:`pick`'s features and False.
        ``q_feats [N, D]`` / ``q_points [N, 3]``: the query's valid points, as given to :meth:`choose`;
        ``motions``: :meth:`choose`'s (the chosen candidate's motion is then not drawn again: the same draws)."""
        fq = F.normalize(q_feats.float(), dim=-1)
        valid = views.visible[0]
        base = self.pick(views, index)
        if motions is not None and index in motions:
            motion = motions[index]
        else:
            _, motion = self._consensus(fq, q_points, views.unit[index], views.visible[index], r_points, valid, True)
        if motion is None:
            return base, False
        T = make_transform(*invert_rt(*motion))  # the motion is query -> reference; the camera the query's
        got = self.describe_at(backbone, reference, r_points, valid, T, K=torch.as_tensor(np.asarray(query.K)),
                               size_hw=tuple(np.asarray(query.depth).shape), cloud=views.cloud)  # fmt: skip
        if got is None:
            return base, False
        f, seen = got[0][0], got[1]
        s, _ = self._consensus(fq, q_points, F.normalize(f, dim=-1), seen, r_points, valid)
        if s <= int(support[index]):
            return base, False
        return torch.where(seen[:, None], f, base), True

    def pair_features(self, backbone: torch.nn.Module, query: Any, reference: Any, q_points: torch.Tensor,
                      q_pix: torch.Tensor, q_valid: torch.Tensor, r_points: torch.Tensor, r_pix: torch.Tensor,
                      r_valid: torch.Tensor, views: NovelViews | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """One pair's features for the network: the query's (masked) and the reference's at the chosen candidate
        (refined with :attr:`refine`).

        Args:
            query, reference: the views (``rgb, depth, K, mask``); q_points ``[N, 3]``, q_pix ``[N, 2]`` (full-image
                pixels), q_valid ``[N]``; r_points ``[M, 3]``, r_pix ``[M, 2]``, r_valid ``[M]``: the sampled points.
            views: :meth:`describe_reference` of these reference points when already computed (a cache).

        Returns:
            ``(q_feats [N, D], r_feats [M, D], info)``; info: ``views`` (for a cache), ``candidate`` (index),
            ``support`` (its consensus), ``support_own`` (the reference's own, candidate 0; -1 when the prefilter
            left it out), ``rotation`` (``[3, 3]`` numpy: the reference camera -> the candidate's, about the
            centroid), ``tilt_deg`` (the angle of its optical axis to the reference's), ``refined``.
        """
        qv, rv = q_valid.bool().cpu(), r_valid.bool().cpu()
        qp, rp = q_points.float().cpu(), r_points.float().cpu()
        if views is None:
            views = self.describe_reference(backbone, reference, rp, r_pix.cpu(), rv)
        fq = self.describe_query(backbone, query, q_pix.cpu())
        motions: dict | None = {} if self.refine else None
        k, support = self.choose(fq[qv], qp[qv], views, rp, motions)
        fr, refined = self.pick(views, k), False
        if self.refine:
            fr, refined = self.refine_choice(backbone, reference, query, fq[qv], qp[qv], views, rp, k, support,
                                             motions)  # fmt: skip
        Rv = views.rotations[k]
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(Rv[2, 2])))))  # the optical axis' turn
        info = {"views": views, "candidate": k, "support": int(support[k]), "support_own": int(support[0]),
                "rotation": Rv.numpy(), "tilt_deg": tilt, "refined": refined}
        return fq, fr, info

    @staticmethod
    def pick(views: NovelViews, index: int) -> torch.Tensor:
        """The reference's features ``[M, D]`` at candidate ``index``: the rendering's where it sees the point,
        the reference's own (candidate 0) elsewhere."""
        return torch.where(views.visible[index][:, None], views.feats[index], views.feats[0])
