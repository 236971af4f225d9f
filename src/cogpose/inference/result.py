"""The result of one pose estimate: :class:`PoseResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = ["PoseResult", "results_from_outputs"]


@dataclass
class PoseResult:
    """Relative pose of the reference camera in the query camera, plus per-point evidence.

    Attributes:
        R: ``float64 [3, 3]`` and t: ``float64 [3]`` (mm): ``x_query = R @ x_reference + t``.
        score: pose confidence in [0, 1] (see :mod:`cogpose.estimator`).
        conf_query: ``[N]`` per-point confidences of the query points (overlap where > 0.5).
        conf_reference: ``[M]`` per-point confidences of the reference points.
        points_query: ``[N, 3]`` query points (mm, query camera frame).
        points_reference: ``[M, 3]`` reference points (mm, reference camera frame).
        timings: seconds per stage (``preprocess``, ``features``, ``coarse``, ``fine``, ``total``).
        extra: method-specific details. COG: ``R_coarse, t_coarse`` (coarse pose, same direction; the initial
            pose for :meth:`PoseEstimator.refine`, where ``start`` is ``"init"`` instead of ``"coarse"``), ``uv_query``,
            ``uv_reference`` (pixel (u, v) of the points), ``ent``, ``delta_marginal``, ``mean_conf`` (fine
            stage diagnostics), ``matches [K, 2]`` (query index, reference index: the argmax of each row of
            ``M_pq``) with ``match_scores`` (``M_pq`` maximum x query confidence), ``semantic_query`` /
            ``semantic_reference`` (semantic head features S, when the model has them).
        alternatives: the distinct poses that fit best, best first, each ``{"T" [4, 4] reference camera -> query
            camera, "score", "source"}``: the returned pose, then verified candidates at least ``alt_min_deg``
            (30) from every pose before them (:meth:`cogpose.inference.post.PostProcessor.alternatives`; a
            shape-symmetric flip shows here). Empty with ``pipeline="paper"``.
        ambiguous: whether one reference does not decide this pair (:mod:`cogpose.inference.ambiguity`): the
            views share too little surface under the pose, their hues do not agree there, a distinct
            alternative fits almost as well while the hues do not settle it, or a pose that turns the views
            little has feature matches it does not explain; ``ambiguity`` holds the ``reason`` (None when not
            ambiguous) and the evidence (``shared_query``, ``shared_reference``, ``shared``, ``agreement``,
            ``colour_agreement``, ``chroma_agreement``, ``chroma_spread``, ``consensus_pose``, ``rotation_deg``,
            ``runner_up``, ...).
    """

    R: np.ndarray
    t: np.ndarray
    score: float
    conf_query: np.ndarray
    conf_reference: np.ndarray
    points_query: np.ndarray
    points_reference: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    alternatives: list[dict] = field(default_factory=list)
    ambiguous: bool = False
    ambiguity: dict[str, Any] = field(default_factory=dict)

    @property
    def T(self) -> np.ndarray:
        """``float64 [4, 4]`` reference camera -> query camera."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T


def _colours(batch: dict, side: str, b: int) -> torch.Tensor | None:
    """Colours ``[n, 3]`` of pair ``b``'s valid points of ``side`` (``"q"`` / ``"r"``), from the crop at their
    crop coordinates (None when the batch has no crops)."""
    from cogpose.inference.post import point_colours

    if f"{side}_image" not in batch or f"{side}_uv" not in batch:
        return None
    return point_colours(batch, side, b)[batch[f"{side}_valid"][b]]


def results_from_outputs(out: dict, batch: dict, R_rq: Any, t_rq: Any, scores: Any, post_info: list[dict],
                         timings: dict[str, float], post: Any = None, appearance: Any = None,
                         **common: Any) -> list[PoseResult]:
    """One :class:`PoseResult` per pair of a batch from the network's outputs ``out`` and the chosen poses
    ``R_rq [B, 3, 3]``, ``t_rq [B, 3]`` (query -> reference, mm; returned inverted, reference -> query) with their
    ``scores [B]``; ``post_info``: per-pair details of the post-processing, ``common``: entries of every ``extra``.
    ``post``: the :class:`~cogpose.inference.post.PostConfig` whose ``amb_*`` thresholds set ``ambiguous`` (None:
    the defaults); ``appearance``: the backbone columns of the appearance evidence (None: geometry only)."""
    from cogpose.geometry.transforms import invert_rt
    from cogpose.inference.ambiguity import appearance_consensus, assess, pose_evidence
    from cogpose.inference.post import PostConfig
    from cogpose.matching.correspondence import delta_marginal

    post = post or PostConfig()

    R_qr, t_qr = invert_rt(R_rq, t_rq)
    start = out["coarse"] if out["coarse"] is not None else out["start"]
    Rc_qr, tc_qr = invert_rt(start["R_mm"].double(), start["t_mm"].double())
    last = out["fine"][-1] if out["fine"] else out["coarse"]
    dm = delta_marginal(last["log_plan"].float(), last["ot_w_p"], last["ot_w_q"], last["valid_p"], last["valid_q"])
    # hard matches for visualisation: each valid query point -> its most likely reference point
    best_p, best_j = last["M_pq"].float().max(-1)  # [B, N]
    S_q, S_r = last.get("S_p"), last.get("S_q")
    results = []
    for b in range(len(R_qr)):
        info = dict(post_info[b])
        alts = []
        for k, a in enumerate(info.pop("alternatives", [])):  # query -> reference; the first is the returned pose
            T = np.eye(4)
            if k == 0:  # the winner, as finally returned (a refined winner replaces the post-processing's)
                T[:3, :3], T[:3, 3], score = R_qr[b].cpu().numpy(), t_qr[b].cpu().numpy(), float(scores[b])
            else:
                (T[:3, :3], T[:3, 3]), score = invert_rt(a["R"], a["t"]), float(a["score"])
            alts.append({"T": T, "score": score, "source": a["source"]})
        vq_t, vr_t = batch["q_valid"][b], batch["r_valid"][b]
        feats = (None, None)
        if appearance is not None and "q_feats" in batch:
            feats = (batch["q_feats"][b][vq_t][:, appearance], batch["r_feats"][b][vr_t][:, appearance])
        ev = pose_evidence(torch.as_tensor(R_rq[b]), torch.as_tensor(t_rq[b]), batch["q_points"][b][vq_t],
                           batch["r_points"][b][vr_t], *feats, C_p=_colours(batch, "q", b), C_q=_colours(batch, "r", b))
        if feats[0] is not None:  # does the appearance alone point to a motion, and to this one (evidence only)
            ev.update(appearance_consensus(torch.as_tensor(R_rq[b]), torch.as_tensor(t_rq[b]),
                                           batch["q_points"][b][vq_t], batch["r_points"][b][vr_t], *feats))
        amb, reason, runner_up = assess(ev, alts, post.amb_min_shared, post.amb_min_colour, post.amb_max_runner_up,
                                        post.amb_runner_up_colour, post.amb_consensus_runner_up,
                                        post.amb_consensus_colour, post.amb_runner_up_consensus,
                                        post.amb_close_deg, post.amb_close_consensus, post.amb_min_chroma,
                                        post.amb_chroma_spread)  # fmt: skip
        vq = vq_t.cpu().numpy()
        vr = vr_t.cpu().numpy()
        c_p = last["c_p"][b].float().cpu().numpy()
        c_q = last["c_q"][b].float().cpu().numpy()
        # indices into the valid-only arrays returned in the result
        j = best_j[b].cpu().numpy()
        ok = vq & vr[j]
        matches = np.stack([(np.cumsum(vq) - 1)[ok], (np.cumsum(vr) - 1)[j[ok]]], -1)
        extra = {
            "R_coarse": Rc_qr[b].cpu().numpy(),
            "t_coarse": tc_qr[b].cpu().numpy(),
            "refine_iters": len(out["fine"]),
            "start": "coarse" if out["coarse"] is not None else "init",
            "uv_query": batch["q_pix"][b].cpu().numpy()[vq] if "q_pix" in batch else None,
            "uv_reference": batch["r_pix"][b].cpu().numpy()[vr] if "r_pix" in batch else None,
            "ent": float(last["ent"][b]),
            "delta_marginal": float(dm[b]),
            "mean_conf": float(0.5 * (c_p[vq].mean() + c_q[vr].mean())),
            "matches": matches.astype(np.int64),
            "match_scores": (best_p[b].float().cpu().numpy() * c_p)[ok].astype(np.float64),
            "semantic_query": None if S_q is None else S_q[b].float().cpu().numpy()[vq],
            "semantic_reference": None if S_r is None else S_r[b].float().cpu().numpy()[vr],
            "batch_size": len(R_qr),
            **common,
            **info,
        }
        results.append(PoseResult(
            R=R_qr[b].cpu().numpy(),
            t=t_qr[b].cpu().numpy(),
            score=float(scores[b]),
            conf_query=c_p[vq].astype(np.float64),
            conf_reference=c_q[vr].astype(np.float64),
            points_query=batch["q_points"][b].cpu().numpy()[vq].astype(np.float64),
            points_reference=batch["r_points"][b].cpu().numpy()[vr].astype(np.float64),
            timings=dict(timings),
            extra=extra,
            alternatives=alts,
            ambiguous=amb,
            ambiguity={"reason": reason, **ev, "runner_up": runner_up},
        ))  # fmt: skip
    return results
