"""Class-agnostic object proposals from one RGB-D image (no reference needed).

Everything runs on the image subsampled by ``ProposalConf.stride`` (2: 320 x 240 for VGA), then the chosen masks
are brought back to full resolution (:func:`full_resolution_mask`). Steps:

1. back-project the depth, fit the dominant (supporting) plane by RANSAC on all pixels and remove every pixel on
   it or behind it (:mod:`cogpose.data.segment`'s plane fit and tolerances);
2. split what stays into 3D clusters at two granularities: depth steps only (``"depth"``: touching objects stay
   together) and depth steps plus concave creases (``"crease"``: the segmenter's default cut);
3. merge neighbours: every pair of crease clusters that touch in the image at a similar depth (``"pair"``: the
   inside and the outside of a mug, an object cut in two by an occluder);
4. split by colour: k-means (k = 2, 3) on CIE Lab inside every crease cluster, then connected pieces
   (``"colour"``: a box lying on a block of another colour, which no depth cue separates);
5. drop proposals smaller than ``min_pixels`` or larger than ``max_area`` of the image, and near-duplicates
   (mask IoU above ``dedupe_iou``; the first kind in the order above is kept).

numpy + scipy (``cogpose[data]``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cogpose.data.segment import SegmentParams, _backproject, _clusters, _close_holes, _plane_removed, _support_plane
from cogpose.errors import require

__all__ = ["ProposalConf", "Proposal", "ProposalSet", "propose", "refine_by_colour", "full_resolution_mask",
           "rgb_to_lab"]


@dataclass(frozen=True)
class ProposalConf:
    """Tuning of the proposals.

    Attributes:
        stride: work on every ``stride``-th pixel (1 = full resolution).
        min_pixels: smallest proposal, in full-resolution pixels with depth.
        max_area: largest proposal, as a fraction of the image.
        pair_gap_mm, pair_min_contacts: two clusters are neighbours when at least ``pair_min_contacts``
            (sub-sampled) pixel pairs at most 2 pixels apart differ in depth by less than ``pair_gap_mm``.
        colour_k: k of the colour k-means splits; ``()`` switches step 4 off.
        kmeans_iters, kmeans_points: k-means iterations, and pixels used to fit the centres (all are assigned).
        lightness_weight: weight of L* against a*, b* in the colour distance (shading changes L* most).
        dedupe_iou: proposals overlapping an earlier one by more than this are dropped.
        max_proposals: keep at most this many (largest clusters first within each kind).
        segment: depth segmentation tolerances (plane, depth steps, creases).
        seed: k-means / RANSAC seed (results are deterministic).
    """

    stride: int = 2
    min_pixels: int = 300
    max_area: float = 0.4
    pair_gap_mm: float = 100.0
    pair_min_contacts: int = 4
    colour_k: tuple[int, ...] = (2, 3)
    kmeans_iters: int = 6
    kmeans_points: int = 600
    lightness_weight: float = 0.5
    dedupe_iou: float = 0.92
    max_proposals: int = 80
    segment: SegmentParams = field(default_factory=SegmentParams)
    seed: int = 0


@dataclass
class Proposal:
    """One candidate object region at the working resolution.

    Attributes:
        mask: ``bool [h, w]`` at the working resolution (``ProposalSet.stride``).
        kind: ``"depth"``, ``"crease"``, ``"pair"`` or ``"colour"`` (module docstring).
        parts: the crease clusters it is made of (for ``"pair"`` / ``"colour"`` the source clusters).
    """

    mask: np.ndarray
    kind: str
    parts: tuple[int, ...] = ()


@dataclass
class ProposalSet:
    """The proposals of one image and what they were computed from (working resolution).

    Attributes:
        proposals: the proposals, in the order of the module docstring.
        depth: ``float64 [h, w]`` depth (mm) at the working resolution; ``K`` its ``[3, 3]`` intrinsics.
        points: ``float64 [h, w, 3]`` back-projected pixels (mm, camera frame).
        lab: ``float32 [h, w, 3]`` CIE Lab colour at the working resolution.
        off_plane: ``bool [h, w]`` pixels with depth not removed as the supporting plane.
        plane_fraction: share of the valid pixels on the supporting plane (0 without one).
        stride: subsampling of the working resolution; ``shape``: the full image ``(H, W)``.
    """

    proposals: list[Proposal]
    depth: np.ndarray
    K: np.ndarray
    points: np.ndarray
    lab: np.ndarray
    off_plane: np.ndarray
    plane_fraction: float
    stride: int
    shape: tuple[int, int]
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.proposals)


# ------------------------------------------------------------------------------------------------ colour
def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB ``uint8 [..., 3]`` -> CIE Lab (D65) ``float32 [..., 3]`` (L* in 0..100)."""
    c = np.asarray(rgb, dtype=np.float32) / 255.0
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]], np.float32)
    xyz = c @ m.T / np.array([0.95047, 1.0, 1.08883], np.float32)
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16.0 / 116.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], -1).astype(np.float32)


def _downsample_rgb(rgb: np.ndarray, s: int) -> np.ndarray:
    """Mean over ``s x s`` blocks, ``uint8 [H, W, 3]`` -> ``float32 [H // s, W // s, 3]`` (0..255)."""
    H, W = rgb.shape[:2]
    h, w = H // s, W // s
    return rgb[: h * s, : w * s].astype(np.float32).reshape(h, s, w, s, 3).mean((1, 3))


def _sq_dist(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Squared distances ``[N, k]`` of points ``x [N, d]`` to centres ``c [k, d]``."""
    return (x * x).sum(1)[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None]


def _kmeans(x: np.ndarray, k: int, iters: int, n_fit: int, rng: np.random.Generator) -> np.ndarray:
    """Labels ``int [N]`` of k-means (k-means++ start) on ``x [N, d]``, centres fit on at most ``n_fit`` points."""
    fit = x if len(x) <= n_fit else x[rng.choice(len(x), n_fit, replace=False)]
    c = fit[rng.integers(len(fit))][None].copy()
    for _ in range(1, k):
        d2 = np.maximum(_sq_dist(fit, c).min(1), 0.0)
        nxt = fit[rng.choice(len(fit), p=d2 / d2.sum())] if d2.sum() > 0 else fit[rng.integers(len(fit))]
        c = np.concatenate([c, nxt[None]], 0)
    for _ in range(iters):
        lab = np.argmin(_sq_dist(fit, c), 1)
        for j in range(k):
            if np.any(lab == j):
                c[j] = fit[lab == j].mean(0)
    return np.argmin(_sq_dist(x, c), 1)


# ------------------------------------------------------------------------------------------------ neighbours
def _neighbour_pairs(labels: np.ndarray, z: np.ndarray, gap_mm: float, min_contacts: int) -> list[tuple[int, int]]:
    """Pairs ``(a, b)``, ``a < b``, of labels touching within 2 pixels at a depth difference under ``gap_mm``."""
    h, w = labels.shape
    keys = []
    n = int(labels.max()) + 1
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1), (0, 2), (2, 0), (2, 2), (2, -2)):
        ys0, ys1 = slice(0, h - dy), slice(dy, h)
        xs0, xs1 = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        la, lb = labels[ys0, xs0], labels[ys1, xs1]
        ok = (la >= 0) & (lb >= 0) & (la != lb) & (np.abs(z[ys0, xs0] - z[ys1, xs1]) < gap_mm)
        a, b = np.minimum(la[ok], lb[ok]), np.maximum(la[ok], lb[ok])
        keys.append(a * n + b)
    if not keys:
        return []
    uniq, counts = np.unique(np.concatenate(keys), return_counts=True)
    return [(int(u // n), int(u % n)) for u, c in zip(uniq, counts) if c >= min_contacts]


def _label_masks(labels: np.ndarray, min_px: int) -> dict[int, np.ndarray]:
    """``{label: bool [h, w]}`` of the labels with at least ``min_px`` pixels, largest first."""
    counts = np.bincount(labels[labels >= 0].ravel()) if (labels >= 0).any() else np.zeros(0, np.int64)
    order = [int(i) for i in np.argsort(-counts) if counts[i] >= min_px]
    return {i: labels == i for i in order}


# ------------------------------------------------------------------------------------------------ proposals
def propose(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, conf: ProposalConf | None = None) -> ProposalSet:
    """Proposals of one RGB-D image (module docstring).

    Args:
        rgb: ``uint8 [H, W, 3]``; depth_mm: ``[H, W]`` mm (0 = missing); K: ``[3, 3]``.
        conf: :class:`ProposalConf` (defaults when ``None``).
    """
    ndimage = require("scipy.ndimage", "data")
    c = conf or ProposalConf()
    p = c.segment
    s = max(1, int(c.stride))
    H, W = depth_mm.shape
    z = np.asarray(depth_mm, np.float64)[::s, ::s][: H // s, : W // s]
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    Ks = np.asarray(K, np.float64).copy()
    Ks[:2] /= s  # pixel (i, j) of the subsampled grid is full-resolution pixel (s i, s j)
    lab = rgb_to_lab(_downsample_rgb(np.asarray(rgb), s)) if s > 1 else rgb_to_lab(rgb)
    pts = _backproject(z, Ks, 0, 0)
    valid = z > 0
    plane = _support_plane(pts, z, valid, p)
    removed = _plane_removed(pts, valid, plane, p)
    keep = valid & ~removed
    min_px = max(4, int(round(c.min_pixels / (s * s))))
    max_px = c.max_area * z.size
    out: list[Proposal] = []

    def add(mask: np.ndarray, kind: str, parts: tuple[int, ...]) -> None:
        n = int(mask.sum())
        if min_px <= n <= max_px:
            out.append(Proposal(mask, kind, parts))

    info: dict[str, Any] = {"plane_fraction": 0.0 if plane is None else plane.inlier_fraction}
    if keep.sum() >= min_px:
        no_crease = dataclasses.replace(p, crease_mm=1e9, crease_rel=1e9)  # depth steps only
        coarse, _ = _clusters(z, keep, Ks, no_crease)
        fine, _ = _clusters(z, keep, Ks, p)
        coarse_masks = _label_masks(coarse, min_px)
        fine_masks = _label_masks(fine, min_px)
        info.update(depth_clusters=len(coarse_masks), crease_clusters=len(fine_masks))
        for m in coarse_masks.values():
            add(m, "depth", ())
        for i, m in fine_masks.items():
            add(m, "crease", (i,))
        fine_big = np.where(np.isin(fine, list(fine_masks)), fine, -1)
        for a, b in _neighbour_pairs(fine_big, z, c.pair_gap_mm, c.pair_min_contacts):
            add(fine_masks[a] | fine_masks[b], "pair", (a, b))
        if c.colour_k:
            rng = np.random.default_rng(c.seed)
            wts = np.array([c.lightness_weight, 1.0, 1.0], np.float32)
            struct = np.ones((3, 3), bool)
            for i, m in fine_masks.items():
                if m.sum() < 2 * min_px:
                    continue
                ys, xs = np.nonzero(m)
                box = (slice(max(ys.min() - 1, 0), ys.max() + 2), slice(max(xs.min() - 1, 0), xs.max() + 2))
                mc = m[box]
                x = lab[box][mc] * wts
                for k in c.colour_k:
                    km = _kmeans(x, k, c.kmeans_iters, c.kmeans_points, rng)
                    for j in range(k):
                        sub = np.zeros_like(mc)
                        sub[mc] = km == j
                        sub = ndimage.binary_opening(sub, structure=struct) & sub
                        pieces, n_p = ndimage.label(sub, structure=struct)
                        if n_p == 0:
                            continue
                        sizes = np.bincount(pieces.ravel())[1:]
                        for q in np.nonzero(sizes >= min_px)[0]:
                            piece = np.zeros_like(m)
                            piece[box] = pieces == q + 1
                            add(piece, "colour", (i,))
    # near-duplicates: drop a proposal overlapping an earlier one by more than dedupe_iou (boxes first)
    kept: list[Proposal] = []
    meta: list[tuple[int, int, int, int, int]] = []
    for prop in out:
        ys, xs = np.nonzero(prop.mask)
        box = (int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max()), len(ys))
        dup = False
        for other, (y0, y1, x0, x1, n) in zip(kept, meta):
            if y0 > box[1] or box[0] > y1 or x0 > box[3] or box[2] > x1:
                continue
            if min(n, box[4]) < c.dedupe_iou * max(n, box[4]):
                continue  # sizes too different for the IoU to reach dedupe_iou
            sl = (slice(min(y0, box[0]), max(y1, box[1]) + 1), slice(min(x0, box[2]), max(x1, box[3]) + 1))
            inter = np.count_nonzero(prop.mask[sl] & other.mask[sl])
            if inter and inter / (n + box[4] - inter) > c.dedupe_iou:
                dup = True
                break
        if not dup:
            kept.append(prop)
            meta.append(box)
        if len(kept) >= c.max_proposals:
            break
    info["proposals"] = len(kept)
    return ProposalSet(proposals=kept, depth=z, K=Ks, points=pts, lab=lab, off_plane=keep,
                       plane_fraction=info["plane_fraction"], stride=s, shape=(H, W), info=info)


def full_resolution_mask(mask: np.ndarray, depth_mm: np.ndarray, stride: int, params: SegmentParams | None = None
                         ) -> np.ndarray:
    """A working-resolution mask ``bool [h, w]`` -> ``bool [H, W]`` on the full image.

    Each full-resolution pixel takes its block's value; a pixel with depth is then kept only when its depth is
    within the depth-step tolerance of the block's pixel (so a block on an object's edge gives back its background
    pixels), and pixels without depth enclosed by the mask join it (the segmenter's hole closing).
    """
    p = params or SegmentParams()
    H, W = depth_mm.shape
    s = int(stride)
    if s == 1:
        up = mask.copy()
    else:
        up = np.zeros((H, W), bool)
        h, w = mask.shape
        up[: h * s, : w * s] = np.repeat(np.repeat(mask, s, 0), s, 1)
    z = np.asarray(depth_mm, np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    if s > 1:
        zb = np.zeros((H, W))
        h, w = mask.shape
        zb[: h * s, : w * s] = np.repeat(np.repeat(z[::s, ::s][:h, :w], s, 0), s, 1)
        ok = (z > 0) & (zb > 0) & (np.abs(z - zb) < np.maximum(p.jump_mm, p.jump_rel * zb))
        up &= ok | (z <= 0)
        # a block without depth: keep its pixels that have depth only when a neighbouring mask pixel agrees
        up &= ~((z > 0) & (zb <= 0))
    ys, xs = np.nonzero(up)
    if len(ys) == 0:
        return up
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    region = np.zeros((H, W), bool)
    region[y0:y1, x0:x1] = True
    side = min(y1 - y0, x1 - x0)
    radius = max(p.close_px_min, int(round(p.close_px_frac * side)))
    sub = (slice(y0, y1), slice(x0, x1))
    closed = _close_holes(up[sub], z[sub] <= 0, region[sub], radius)
    out = up.copy()
    out[sub] = closed
    return out


def refine_by_colour(props: ProposalSet, mask: np.ndarray, object_hist: Any, bins: tuple[int, int, int],
                     grow: float = 0.5, smooth_px: int = 1) -> np.ndarray | None:
    """Re-cut a proposal with the reference's colours: a mask ``bool [h, w]`` or ``None`` (nothing left).

    The region searched is the proposal dilated by ``grow`` x its bounding box's larger side, off the plane. Each
    pixel there gets the back-projected probability of being the object (:func:`~cogpose.detect.scoring.
    colour_probability`: the reference histogram against the region's), averaged over a ``(2 smooth_px + 1)^2``
    window; the pixels above 0.5 that are connected (in the image) to the proposal's own such pixels form the new
    mask. This separates touching objects of different colours that depth merged (an object lying on another,
    the end of a pen in front of a box).
    """
    from cogpose.detect.scoring import colour_probability, colour_stats

    ndimage = require("scipy.ndimage", "data")
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return None
    r = max(2, int(round(grow * max(np.ptp(ys) + 1, np.ptp(xs) + 1))))
    h, w = mask.shape
    box = (slice(max(ys.min() - r, 0), min(ys.max() + r + 1, h)), slice(max(xs.min() - r, 0), min(xs.max() + r + 1, w)))
    m = mask[box]
    dist = ndimage.distance_transform_edt(~m)
    region = (dist <= r) & props.off_plane[box]
    lab = props.lab[box]
    prob = np.where(region, colour_probability(lab, object_hist, colour_stats(lab[region], bins), bins), 0.0)
    if smooth_px > 0:
        prob = ndimage.uniform_filter(prob, size=2 * smooth_px + 1, mode="constant")
    fg = (prob > 0.5) & region
    fg = ndimage.binary_opening(fg, structure=np.ones((3, 3), bool)) & fg
    lab_cc, n = ndimage.label(fg, structure=np.ones((3, 3), bool))
    if n == 0:
        return None
    ids = np.unique(lab_cc[m & fg])
    ids = ids[ids > 0]
    if len(ids) == 0:
        return None
    out = np.zeros_like(mask)
    out[box] = np.isin(lab_cc, ids)
    return out
