"""In-plane rotation search: describe the query crop at several in-plane rotations, keep the one that matches.

The image backbones (XFeat, MobileNetV2) are not invariant to rotations of the image: the same surface point,
seen in two views whose cameras differ by a roll about the viewing axis, gets two different descriptors. Wide
baselines between views of a freely posed object almost always carry such a roll (on the synthetic yardstick a
relative rotation of 90-180 deg about a random axis has an in-plane part of tens of degrees). This module
describes the query crop rotated by ``K`` angles ``2 pi k / K`` about its centre (features sampled at the same
3D points, whose pixels rotate with the image) and chooses, per pair, the rotation whose nearest-neighbour
matches to the (unrotated) reference are the most *geometrically* consistent: the largest RANSAC consensus of
the mutual nearest neighbours under one rigid motion. Only the query's features change; its points, the
reference and everything after the features stay as they were.

The choice by consensus, not by descriptor similarity, is measured (docs/FEATURES.md, "In-plane rotation search"):
choosing by the mean best cosine brings less than half of what an oracle choice would, the RANSAC consensus most of
it. The same idea as testing several rotations of a template (SAM-6D's and FoundationPose's in-plane rotation
hypotheses), applied to the features instead of the pose.

Shapes: ``B`` pairs, ``K`` rotations, query points ``N``, reference points ``M``, features ``D``; images
``[B, S, S, 3]`` uint8 square crops, pixels ``uv [B, N, 2]`` in the package convention (pixel centres at
integers, :mod:`cogpose.features.common`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cogpose.errors import InputError
from cogpose.features.common import backbone_features
from cogpose.geometry.alignment import weighted_umeyama

__all__ = ["rotate_crops", "rotate_pixels", "RotatedBackbone", "InPlaneSearch", "choose_in_batch"]


def rotate_crops(images: torch.Tensor, theta: float) -> torch.Tensor:
    """Square crops ``images [B, S, S, 3]`` uint8 rotated by ``theta`` (rad) about their centre, counter-clockwise
    as seen on screen (u right, v down); outside the crop is black. A point at pixel ``uv`` of the input lies at
    :func:`rotate_pixels` ``(uv, S, theta)`` of the output. Multiples of 90 deg are exact (``torch.rot90``)."""
    if images.ndim != 4 or images.shape[1] != images.shape[2] or images.shape[-1] != 3:
        raise InputError(f"images: expected square crops [B, S, S, 3], got {tuple(images.shape)}")
    quarter = theta / (math.pi / 2)
    if abs(quarter - round(quarter)) < 1e-9:  # exact; rot90 by -1 maps (row v, col u) -> (row u, col S-1-v)
        return torch.rot90(images, (-int(round(quarter))) % 4, dims=(1, 2)).contiguous()
    B, S = images.shape[0], images.shape[1]
    x = images.permute(0, 3, 1, 2).float()
    c, s = math.cos(theta), math.sin(theta)
    # the output pixel x' samples the input at R^-1 (x' - centre) + centre; on a square crop the normalised
    # coordinates of affine_grid (align_corners=False) are the pixel ones scaled alike in u and v
    inv = torch.tensor([[c, s, 0.0], [-s, c, 0.0]], dtype=x.dtype, device=x.device).expand(B, 2, 3)
    grid = F.affine_grid(inv, list(x.shape), align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def rotate_pixels(uv: torch.Tensor, size: int, theta: float) -> torch.Tensor:
    """Pixels ``uv [..., 2]`` of an ``size x size`` crop -> their place in :func:`rotate_crops` ``(., theta)``."""
    c, s = math.cos(theta), math.sin(theta)
    centre = (size - 1) / 2.0
    R = uv.new_tensor([[c, -s], [s, c]])
    return (uv - centre) @ R.T + centre


class RotatedBackbone(torch.nn.Module):
    """``base`` run on the crops rotated by ``theta`` (rad), sampled at the rotated pixels of the same points: the
    features of the view as a camera rolled by ``theta`` would describe it. Same interface and ``dim`` as ``base``."""

    def __init__(self, base: torch.nn.Module, theta: float):
        super().__init__()
        self.base, self.theta = base, float(theta)
        self.dim = int(getattr(base, "dim", 0))
        self.needs_points = bool(getattr(base, "needs_points", False))

    def forward(self, images: torch.Tensor, uv: torch.Tensor, points: torch.Tensor | None = None,
                valid: torch.Tensor | None = None) -> torch.Tensor:
        S = images.shape[1]
        return backbone_features(self.base, rotate_crops(images, self.theta), rotate_pixels(uv, S, self.theta),
                                 points, valid)  # fmt: skip


@dataclass
class InPlaneSearch:
    """Describe the query at ``angles`` in-plane rotations and choose the one whose matches agree on one pose.

    Args:
        angles: number ``K`` of rotations ``2 pi k / K`` (``k = 0`` is the unrotated crop); 1 = off.
        iters: RANSAC draws of 3 mutual nearest neighbours per rotation.
        inlier_frac: a match is an inlier of a draw's pose when the moved query point lies within this share of
            the reference cloud's size (twice its largest distance from its centroid) of its match.
        seed: the draws' generator seed (the choice is deterministic).
    """

    angles: int = 8
    iters: int = 300
    inlier_frac: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        if self.angles < 1:
            raise InputError(f"inplane angles: must be >= 1, got {self.angles}")
        if self.iters < 1:
            raise InputError(f"inplane iters: must be >= 1, got {self.iters}")

    @property
    def thetas(self) -> list[float]:
        return [2 * math.pi * k / self.angles for k in range(self.angles)]

    def describe(self, backbone: torch.nn.Module, images: torch.Tensor, uv: torch.Tensor,
                 points: torch.Tensor | None = None, valid: torch.Tensor | None = None,
                 first: torch.Tensor | None = None) -> torch.Tensor:
        """Features ``[K, B, N, D]`` of the views rotated by each angle, at the same points (``first``: the
        unrotated features ``[B, N, D]`` when already computed)."""
        out = []
        for k, theta in enumerate(self.thetas):
            if k == 0 and first is not None:
                out.append(first)
                continue
            out.append(RotatedBackbone(backbone, theta)(images, uv, points, valid).float())
        return torch.stack(out)

    @staticmethod
    def mutual_matches(fq: torch.Tensor, fr: torch.Tensor) -> torch.Tensor:
        """Mutual cosine nearest neighbours ``[L, 2]`` (query index, reference index) of ``fq [N, D]``, ``fr [M, D]``."""
        S = F.normalize(fq.float(), dim=-1) @ F.normalize(fr.float(), dim=-1).T
        a = S.argmax(-1)
        keep = S.argmax(0)[a] == torch.arange(S.shape[0], device=S.device)
        return torch.stack([torch.nonzero(keep)[:, 0], a[keep]], -1)

    def draw_inliers(self, pq: torch.Tensor, pr: torch.Tensor, matches: torch.Tensor, tau: float,
                     generator: torch.Generator) -> torch.Tensor:
        """For each of ``iters`` rigid motions drawn from 3 of the ``matches [L, 2]`` (``L >= 3``) between
        ``pq [N, 3]`` and ``pr [M, 3]``, which matches it brings within ``tau``: ``[iters, L]`` bool."""
        L = matches.shape[0]
        X, Y = pq[matches[:, 0]].float(), pr[matches[:, 1]].float()
        idx = torch.randint(0, L, (self.iters, 3), generator=generator).to(X.device)
        fit = weighted_umeyama(X[idx], Y[idx])
        # squared distances in float32 (mm-sized clouds: far finer than tau); no norm pass over [iters, L, 3]
        moved = torch.baddbmm(fit.t[:, None, :], X.expand(self.iters, L, 3), fit.R.transpose(1, 2))
        return (moved - Y).square_().sum(-1) < tau * tau

    def consensus(self, pq: torch.Tensor, pr: torch.Tensor, matches: torch.Tensor, tau: float,
                  generator: torch.Generator) -> int:
        """The largest number of ``matches [L, 2]`` between ``pq [N, 3]`` and ``pr [M, 3]`` that one rigid motion
        of ``iters`` drawn from 3 matches brings within ``tau`` (the RANSAC consensus)."""
        if matches.shape[0] < 3:
            return int(matches.shape[0])
        return int(self.draw_inliers(pq, pr, matches, tau, generator).sum(1).max())

    def motion(self, pq: torch.Tensor, pr: torch.Tensor, matches: torch.Tensor, tau: float,
               generator: torch.Generator) -> tuple[int, tuple[torch.Tensor, torch.Tensor] | None]:
        """:meth:`consensus` and the best draw's motion re-fitted on its inliers: ``(consensus, (R [3, 3],
        t [3]))``, ``pq`` -> ``pr``, float64 (None with fewer than 3 matches)."""
        if matches.shape[0] < 3:
            return int(matches.shape[0]), None
        inl = self.draw_inliers(pq, pr, matches, tau, generator)
        best = inl[int(inl.sum(1).argmax())]
        X, Y = pq[matches[:, 0]].double(), pr[matches[:, 1]].double()
        fit = weighted_umeyama(X[None], Y[None], best[None].double())
        return int(best.sum()), (fit.R[0], fit.t[0])

    def choose(self, q_feats: torch.Tensor, r_feats: torch.Tensor, q_points: torch.Tensor, r_points: torch.Tensor,
               q_valid: torch.Tensor, r_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per pair, the rotation whose matches have the largest consensus.

        Args:
            q_feats: ``[K, B, N, D]`` (:meth:`describe`); r_feats ``[B, M, D]``; points ``[B, N | M, 3]`` (mm);
                valid ``[B, N | M]`` bool.

        Returns:
            ``(index [B] long, consensus [K, B] long)``.
        """
        K, B = q_feats.shape[:2]
        if r_feats.shape[0] != B or q_points.shape[:2] != q_feats.shape[1:3]:
            raise InputError(f"inplane choose: q_feats {tuple(q_feats.shape)}, r_feats {tuple(r_feats.shape)} and "
                             f"q_points {tuple(q_points.shape)} disagree")  # fmt: skip
        support = torch.zeros(K, B, dtype=torch.long)
        for b in range(B):
            gen = torch.Generator().manual_seed(self.seed)  # per pair: a pair's choice does not depend on its batch
            vq, vr = q_valid[b], r_valid[b]
            pq, pr = q_points[b][vq], r_points[b][vr]
            if pq.shape[0] < 3 or pr.shape[0] < 3:
                continue
            size = 2 * float((pr - pr.mean(0)).norm(dim=-1).max())
            for k in range(K):
                m = self.mutual_matches(q_feats[k, b][vq], r_feats[b][vr])
                support[k, b] = self.consensus(pq, pr, m, self.inlier_frac * size, gen)
        return support.argmax(0), support  # ties: the smallest angle (k = 0 first)

    @staticmethod
    def pick(q_feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Per pair the chosen rotation's features: ``q_feats [K, B, N, D]``, ``idx [B]`` (:meth:`choose`) ->
        ``[B, N, D]``."""
        return q_feats[idx.to(q_feats.device), torch.arange(q_feats.shape[1], device=q_feats.device)]

    def __call__(self, backbone: torch.nn.Module, images: torch.Tensor, uv: torch.Tensor, q_feats: torch.Tensor,
                 r_feats: torch.Tensor, q_points: torch.Tensor, r_points: torch.Tensor, q_valid: torch.Tensor,
                 r_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The query's features at the chosen rotation ``[B, N, D]`` and the chosen index ``[B]``: ``images`` /
        ``uv`` are the query's crops and pixels, ``q_feats`` their unrotated features."""
        if self.angles == 1:
            return q_feats, torch.zeros(q_feats.shape[0], dtype=torch.long)
        allk = self.describe(backbone, images, uv, q_points, q_valid, first=q_feats)
        idx, _ = self.choose(allk, r_feats, q_points, r_points, q_valid, r_valid)
        return self.pick(allk, idx), idx


def choose_in_batch(batch: dict, search: InPlaneSearch) -> torch.Tensor:
    """A training batch's queries at their chosen in-plane rotation, in place: ``q_feats [B, N, D]`` and
    ``q_feats_rolled [B, K-1, N, D]`` (the view cache's rotated features of the same points,
    ``CachedPairDataset(rolled=...)``) -> ``q_feats`` = the chosen one, ``q_feats_rolled`` removed; the choice
    ``[B]`` (0 = unrotated) is returned and kept as ``batch["inplane_k"]``."""
    rolled = batch.pop("q_feats_rolled")
    if rolled.shape[1] + 1 != search.angles:
        raise InputError(f"q_feats_rolled: {rolled.shape[1]} rotations besides the crop, the search has {search.angles}")
    allk = torch.cat([batch["q_feats"][None], rolled.transpose(0, 1).to(batch["q_feats"].dtype)])
    with torch.no_grad():
        idx, _ = search.choose(allk, batch["r_feats"], batch["q_points"], batch["r_points"], batch["q_valid"],
                               batch["r_valid"])  # fmt: skip
    idx = idx.to(allk.device)
    batch["q_feats"] = search.pick(allk, idx)
    batch["inplane_k"] = idx
    return idx
