"""Validation of a pose model on held-out pairs (pair dicts with GT), reusable outside the training loop.

Errors are those of the user-facing pose ``T_q_r`` (reference camera -> query camera, mm):

* rotation error in degrees (the geodesic angle of ``R_pred^T R_gt``,
  :func:`cogpose.geometry.transforms.pose_errors`),
* translation error ``||t_pred - t_gt||`` in mm,

summarised as the median rotation / translation error, the mean rotation error and the fraction of pairs under
5, 10 and 15 degrees. :func:`validate_model` runs a COG model (+ frozen backbone) on a loader of collated pair
dicts; :func:`evaluate_pose_fn` accepts any ``batch -> (R_q_r [B,3,3], t_q_r [B,3])`` callable, so checkpoints and
baselines can be compared on the same pairs.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import torch

from cogpose.features.common import backbone_features
from cogpose.features.described import append_described
from cogpose.features.inplane import InPlaneSearch, choose_in_batch
from cogpose.geometry.pointcloud import robust_extents
from cogpose.geometry.transforms import invert_rt, make_transform, pose_errors
from cogpose.train import distributed as D

THRESHOLDS_DEG = (5.0, 10.0, 15.0)


def final_pose(out: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The final query -> reference pose ``(R_r_q [B,3,3], t_r_q [B,3])`` of a COG forward output, in input units
    (mm): ``q ~= R p + t``.

    ``out["R"], out["t"]`` when the model gives them; else the last fine refinement iteration (or the coarse
    stage), preferring its ``R_mm, t_mm`` (stage ``R, t`` may be in normalised coordinates).
    """
    if torch.is_tensor(out.get("R")) and torch.is_tensor(out.get("t")):
        return out["R"], out["t"]
    fine = out.get("fine")
    if isinstance(fine, (list, tuple)) and len(fine) > 0:
        stage = fine[-1]
    elif isinstance(fine, Mapping):
        stage = fine
    else:
        stage = out["coarse"]
    if "R_mm" in stage and "t_mm" in stage:
        return stage["R_mm"], stage["t_mm"]
    return stage["R"], stage["t"]


@torch.no_grad()
def match_inlier_ratio(out: Mapping[str, Any], batch: Mapping[str, Any], frac: float = 0.1,
                       extent: torch.Tensor | None = None) -> torch.Tensor:
    """Share of the query points with a GT partner whose argmax match lands near it ``[B]`` (monitoring only).

    In the last stage, a valid query point has a partner when the GT-moved point lies within ``frac`` x the
    reference cloud's extent (an estimate of the object diameter, :func:`cogpose.geometry.pointcloud.robust_extents`:
    the masks' stray points left out; ``extent [B]`` mm: the objects' diameters in its place, as the feature yardstick
    measures)
    of some reference point; its match (the argmax of its row of ``M_pq``) is an inlier when the matched
    reference point is within the same distance of the GT-moved point. This is the number wide-baseline
    training must raise: the pose solve cannot beat a plan whose matches are mostly wrong.
    """
    stage = out["fine"][-1] if out.get("fine") else out["coarse"]
    norm = out["norm"]
    s = norm["scale"][:, None, None].float()
    P = stage["P"].float() * s + norm["center_p"][:, None].float()
    Q = stage["Q"].float() * s + norm["center_q"][:, None].float()
    T = torch.linalg.inv(batch["T_q_r"].double()).float().to(P.device)  # query camera -> reference camera
    Pg = P @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    vp, vq = stage["valid_p"], stage["valid_q"]
    if extent is not None:
        ext = torch.as_tensor(extent, dtype=Q.dtype, device=Q.device).reshape(Q.shape[0])
    else:
        ext = robust_extents(Q, vq)  # [B]
    thr = (frac * ext)[:, None]
    d2 = torch.cdist(Pg, Q).masked_fill(~vq[:, None, :], float("inf"))
    has = (d2.min(-1).values < thr) & vp
    j = stage["M_pq"].float().argmax(-1)
    dj = torch.linalg.norm(torch.gather(Q, 1, j[..., None].expand(-1, -1, 3)) - Pg, dim=-1)
    good = (dj < thr) & has
    return good.sum(1).float() / has.sum(1).clamp_min(1).float()


def summarize_errors(rot_deg: Iterable[float], trans_mm: Iterable[float]) -> dict[str, float]:
    """Median / mean errors and the fraction of pairs under 5/10/15 degrees (NaN errors count as failures)."""
    rot = np.asarray(list(rot_deg), dtype=np.float64)
    trans = np.asarray(list(trans_mm), dtype=np.float64)
    n = int(rot.size)
    out: dict[str, float] = {"n_pairs": float(n)}
    if n == 0:
        for k in ("median_rot_deg", "mean_rot_deg", "median_trans_mm", "mean_trans_mm"):
            out[k] = float("nan")
        for th in THRESHOLDS_DEG:
            out[f"acc_{th:g}deg"] = float("nan")
        return out
    rot_f = np.where(np.isfinite(rot), rot, 180.0)
    trans_f = np.where(np.isfinite(trans), trans, np.inf)
    out["median_rot_deg"] = float(np.median(rot_f))
    out["mean_rot_deg"] = float(np.mean(rot_f))
    out["median_trans_mm"] = float(np.median(trans_f))
    out["mean_trans_mm"] = float(np.mean(trans_f[np.isfinite(trans_f)])) if np.isfinite(trans_f).any() else float("nan")
    for th in THRESHOLDS_DEG:
        out[f"acc_{th:g}deg"] = float(np.mean(rot_f < th))
    return out


def batch_to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Move every tensor of a collated pair dict to ``device`` (non-tensors are kept)."""
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


@torch.no_grad()
def add_features(batch: dict[str, Any], backbone: torch.nn.Module | None, sides: tuple[str, ...] = ("q", "r")) -> dict[str, Any]:
    """Compute ``{s}_feats [B,N,d_f]`` from ``{s}_image [B,S,S,3]`` uint8 + ``{s}_uv [B,N,2]`` with the frozen backbone.

    Runs under ``no_grad`` (the backbone is frozen, paper Sec. 3.1); features are returned as float32. Sides
    whose features are already in the batch (pairs read from a view cache) are left as they are, but for a
    point-described backbone reading its base backbone's cache: the descriptor's columns are appended
    (:func:`cogpose.features.described.append_described`).
    """
    if backbone is None:
        return batch
    for s in sides:
        if f"{s}_feats" in batch and f"{s}_image" not in batch:
            if getattr(backbone, "needs_points", False) and batch[f"{s}_feats"].shape[-1] != int(backbone.dim):
                with torch.no_grad():
                    append_described(batch, backbone, (s,))
            continue
        img, uv = batch[f"{s}_image"], batch[f"{s}_uv"]
        feats = backbone_features(backbone, img, uv, batch.get(f"{s}_points"), batch.get(f"{s}_valid"))
        batch[f"{s}_feats"] = feats.float()
    return batch


def autocast_context(device: torch.device, precision: str):
    """``torch.autocast`` for ``bf16`` / ``fp16`` (a no-op context for ``fp32``)."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    if precision == "fp16":
        return torch.autocast(device_type=device.type, dtype=torch.float16)
    return contextlib.nullcontext()


def evaluate_pose_fn(
    pose_fn: Callable[[dict[str, Any]], tuple[torch.Tensor, torch.Tensor]],
    batches: Iterable[Mapping[str, Any]],
    device: torch.device | str = "cpu",
    max_pairs: int | None = None,
    gather: bool = True,
    progress: bool = False,
) -> tuple[dict[str, float], dict[str, list[float]]]:
    """Run ``pose_fn(batch) -> (R_q_r [B,3,3], t_q_r [B,3])`` over batches with GT and summarise the errors.

    Pairs without GT (``has_gt`` False) are skipped. With ``gather`` the per-pair errors of all ranks are
    collected (each rank sees its own split of the held-out shards). Returns ``(summary, per_pair)`` with
    ``per_pair = {"rot_deg": [...], "trans_mm": [...], "obj_id": [...]}``.
    """
    device = torch.device(device)
    rot_all: list[float] = []
    trans_all: list[float] = []
    obj_all: list[float] = []
    it = batches
    if progress:
        from tqdm import tqdm

        it = tqdm(batches, desc="validate", leave=False, dynamic_ncols=True)
    for batch in it:
        if max_pairs is not None and len(rot_all) >= max_pairs:
            break
        batch = batch_to_device(batch, device)
        has_gt = batch.get("has_gt")
        R_qr, t_qr = pose_fn(batch)
        rot, trans = pose_errors(make_transform(R_qr, t_qr), batch["T_q_r"])
        keep = torch.ones_like(rot, dtype=torch.bool) if has_gt is None else has_gt.to(torch.bool).reshape(-1)
        rot_all += rot[keep].cpu().tolist()
        trans_all += trans[keep].cpu().tolist()
        if "obj_id" in batch and torch.is_tensor(batch["obj_id"]):
            obj_all += batch["obj_id"].reshape(-1)[keep].cpu().tolist()
    if max_pairs is not None:
        rot_all, trans_all, obj_all = rot_all[:max_pairs], trans_all[:max_pairs], obj_all[:max_pairs]
    if gather:
        parts = D.all_gather_object((rot_all, trans_all, obj_all))
        rot_all = [x for p in parts for x in p[0]]
        trans_all = [x for p in parts for x in p[1]]
        obj_all = [x for p in parts for x in p[2]]
    summary = summarize_errors(rot_all, trans_all)
    return summary, {"rot_deg": rot_all, "trans_mm": trans_all, "obj_id": obj_all}


def model_pose_fn(
    model: torch.nn.Module,
    backbone: torch.nn.Module | None,
    precision: str = "fp32",
    inplane: InPlaneSearch | None = None,
) -> Callable[[dict[str, Any]], tuple[torch.Tensor, torch.Tensor]]:
    """Wrap a COG model + frozen backbone as ``batch -> (R_q_r, t_q_r)`` (eval mode, no grad).

    ``inplane``: a batch that carries the query's turned copies (``q_feats_rolled`` [B, K-1, N, D], the caches of
    ``data.cache.inplane``) gives the network the copy this search chooses, as training and the estimator do;
    without it the unrotated query is used.
    """

    @torch.no_grad()
    def fn(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        device = next(model.parameters()).device
        with autocast_context(device, precision):
            if inplane is not None and "q_feats_rolled" in batch:
                choose_in_batch(batch, inplane)
            add_features(batch, backbone)
            out = model(batch)
        R_rq, t_rq = final_pose(out)
        return invert_rt(R_rq.float(), t_rq.float())

    return fn


def validate_model(
    model: torch.nn.Module,
    backbone: torch.nn.Module | None,
    batches: Iterable[Mapping[str, Any]],
    precision: str = "fp32",
    max_pairs: int | None = None,
    gather: bool = True,
    progress: bool = False,
    inplane: InPlaneSearch | None = None,
) -> dict[str, float]:
    """Median rotation / translation errors and accuracies of ``model`` on held-out pair batches.

    The model is put in eval mode for the pass and restored to its previous mode afterwards. ``inplane``: see
    :func:`model_pose_fn`.
    """
    was_training = model.training
    model.eval()
    try:
        device = next(model.parameters()).device
        summary, _ = evaluate_pose_fn(
            model_pose_fn(model, backbone, precision, inplane=inplane), batches, device, max_pairs=max_pairs, gather=gather,
            progress=progress,
        )
    finally:
        model.train(was_training)
    return summary


def identity_pose_fn(batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The trivial baseline ``T_q_r = I`` with the translation that aligns the two clouds' centroids."""
    q, r = batch["q_points"].float(), batch["r_points"].float()
    vq = batch.get("q_valid")
    vr = batch.get("r_valid")
    wq = vq.float() if vq is not None else torch.ones(q.shape[:2], device=q.device)
    wr = vr.float() if vr is not None else torch.ones(r.shape[:2], device=r.device)
    cq = (q * wq[..., None]).sum(1) / wq.sum(1, keepdim=True).clamp_min(1)
    cr = (r * wr[..., None]).sum(1) / wr.sum(1, keepdim=True).clamp_min(1)
    R = torch.eye(3, device=q.device).expand(q.shape[0], 3, 3).clone()
    return R, cq - cr


def format_summary(summary: Mapping[str, float]) -> str:
    """One line: ``n=.. median rot .. deg, median trans .. mm, <5/10/15 deg ..``."""
    def f(x: float, nd: int = 2) -> str:
        return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"

    return (
        f"n={int(summary.get('n_pairs', 0))} median rot {f(summary.get('median_rot_deg'))} deg, "
        f"median trans {f(summary.get('median_trans_mm'))} mm, "
        + ", ".join(f"<{th:g}deg {f(summary.get(f'acc_{th:g}deg'), 3)}" for th in THRESHOLDS_DEG)
    )
