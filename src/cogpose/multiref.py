"""Several references of one object: estimate against each, keep the best, optionally fuse the ones that agree.

Every reference view carries the object pose in its camera, ``reference.pose = T_r_model`` (a view folder's
``reference_pose.json``), so all references share the object's model frame even though they were taken by
different cameras. The query is estimated against each reference (:meth:`PoseEstimator.estimate_batch`, several
pairs per network call); each result gives an object pose in the query camera
``T_q_model_i = T_q_r_i @ T_r_model_i`` (:mod:`cogpose.geometry.transforms`' convention), and those are comparable.

**Selection.** The reference with the highest score wins (the estimator's verification score, the same number
``cogpose estimate`` reports). A reference that overlaps the query little, or shows another object, gets a low
score and loses.

**Fusion** (``fuse=True``, off by default). References whose object pose agrees with the winner's (rotation
within ``agree_deg``, translation within ``agree_frac`` x the query cloud's size) are averaged, weighted by
their scores: the chordal L2 mean of the rotations (the weighted sum of the matrices projected onto SO(3),
:func:`~cogpose.geometry.transforms.orthonormalize`) and the weighted mean of the translations. References that
disagree never enter. It is off by default because on our synthetic views the ICP-polished winner is already as
precise as the average of the good references (docs/USAGE.md, "Several references", gives the numbers); it helps
where the single estimates scatter around the truth (noisy depth, few points).

:func:`estimate_multi` returns a :class:`MultiPoseResult`: the object pose, which reference won and why, and
every reference's score and poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from cogpose.errors import InputError

__all__ = ["ReferenceEstimate", "MultiPoseResult", "estimate_multi", "fuse_poses"]

#: default agreement of two object poses: rotation (deg) and translation (x the query cloud's largest extent)
AGREE_DEG = 5.0
AGREE_FRAC = 0.05


@dataclass
class ReferenceEstimate:
    """The estimate against one reference.

    Attributes:
        index: position in the list of references; name: the view's name.
        score: the estimator's score of the pair.
        T_query_reference: ``[4, 4]`` reference camera -> query camera (mm), the plain pair result.
        T_query_model: ``[4, 4]`` object pose in the query camera, ``T_query_reference @ reference.pose``.
        rotation_to_winner_deg, translation_to_winner_mm: distance of ``T_query_model`` to the winner's.
        agrees: within the agreement tolerance of the winner (the winner agrees with itself).
        fused: entered the fused pose (``fuse=True`` only).
        result: the :class:`~cogpose.estimator.PoseResult`.
    """

    index: int
    name: str
    score: float
    T_query_reference: np.ndarray
    T_query_model: np.ndarray
    rotation_to_winner_deg: float = 0.0
    translation_to_winner_mm: float = 0.0
    agrees: bool = False
    fused: bool = False
    result: Any = field(default=None, repr=False)

    def to_json(self) -> dict:
        return {
            "index": self.index, "name": self.name, "score": self.score,
            "T_query_reference": self.T_query_reference.tolist(), "T_query_model": self.T_query_model.tolist(),
            "rotation_to_winner_deg": self.rotation_to_winner_deg,
            "translation_to_winner_mm": self.translation_to_winner_mm,
            "agrees_with_winner": self.agrees, "fused": self.fused,
            "hypothesis": (self.result.extra or {}).get("hypothesis") if self.result is not None else None,
        }  # fmt: skip


@dataclass
class MultiPoseResult:
    """Object pose in the query camera from several references.

    Attributes:
        T_query_model: ``[4, 4]`` model -> query camera (mm): the winner's, or the fused pose with ``fuse=True``.
        score: the winner's score.
        winner: index of the winning reference; reason: one line saying why it won (and what was fused).
        references: one :class:`ReferenceEstimate` per reference, in the order given.
        fused: the pose is the fusion of ``n_fused`` >= 2 references (False: the winner's own pose).
    """

    T_query_model: np.ndarray
    score: float
    winner: int
    reason: str
    references: list[ReferenceEstimate]
    fused: bool = False
    n_fused: int = 1

    @property
    def R(self) -> np.ndarray:
        return self.T_query_model[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_query_model[:3, 3]

    @property
    def result(self) -> Any:
        """The winner's :class:`~cogpose.estimator.PoseResult` (its ``T`` is reference -> query of the winner)."""
        return self.references[self.winner].result

    @property
    def winner_reference(self) -> ReferenceEstimate:
        return self.references[self.winner]

    def to_json(self) -> dict:
        return {
            "T_query_model": self.T_query_model.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
            "score": self.score, "winner": self.winner, "winner_name": self.references[self.winner].name,
            "reason": self.reason, "fused": self.fused, "n_fused": self.n_fused,
            "references": [r.to_json() for r in self.references],
        }  # fmt: skip


def fuse_poses(Ts: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """Weighted mean of rigid transforms ``[4, 4]``: chordal L2 mean of the rotations (weighted sum of the
    matrices projected onto SO(3)) and the weighted mean of the translations. Meant for poses that agree."""
    from cogpose.geometry.transforms import orthonormalize

    Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(Ts) == 0 or len(w) != len(Ts):
        raise InputError(f"fuse_poses: {len(Ts)} poses and {len(w)} weights")
    w = np.clip(w, 0.0, None)
    w = w / w.sum() if w.sum() > 0 else np.full(len(Ts), 1.0 / len(Ts))
    T = np.eye(4)
    T[:3, :3] = orthonormalize(np.einsum("i,ijk->jk", w, Ts[:, :3, :3]))
    T[:3, 3] = w @ Ts[:, :3, 3]
    return T


def _reference_poses(references: Sequence[Any]) -> list[np.ndarray]:
    from cogpose.data.validation import check_pose

    poses = []
    for i, ref in enumerate(references):
        name = getattr(ref, "name", "") or f"references[{i}]"
        pose = getattr(ref, "pose", None)
        if pose is None:
            raise InputError(
                f"reference '{name}': no object pose (reference.pose / reference_pose.json); with several references "
                "each one needs the object pose in its camera so that all share the object frame"
            )
        src = (getattr(ref, "sources", None) or {}).get("pose", f"reference '{name}': pose")
        T = check_pose(pose, src)
        # the model origin lies at about the depth the object is seen at: a translation 20x smaller or larger than
        # the median depth is a pose in metres (or cm), not mm
        valid = np.asarray(ref.mask) & (np.asarray(ref.depth) > 0)
        depth = float(np.median(ref.depth[valid])) if valid.any() else 0.0
        dist = float(np.linalg.norm(T[:3, 3]))
        if depth > 0 and not (0.05 * depth <= dist <= 20.0 * depth):
            raise InputError(f"{src}: the object origin is {dist:.3g} from the camera by this pose but the object is "
                             f"seen at ~{depth:.0f} mm depth; the translation must be in mm")
        poses.append(T)
    return poses


def estimate_multi(
    estimator: Any,
    query: Any,
    references: Sequence[Any],
    fuse: bool = False,
    agree_deg: float = AGREE_DEG,
    agree_frac: float = AGREE_FRAC,
    batch_size: int = 8,
) -> MultiPoseResult:
    """Object pose in the query camera from several references (module docstring).

    Args:
        estimator: a :class:`~cogpose.estimator.PoseEstimator`.
        query: the query :class:`~cogpose.data.views.RGBDView`.
        references: views of the same object, each with ``pose = T_r_model`` (mm).
        fuse: average the references that agree with the winner (score-weighted).
        agree_deg, agree_frac: agreement tolerance, rotation (deg) and translation (x the query cloud's largest
            robust extent, :func:`cogpose.checks.view_stats`).
        batch_size: pairs per network call.

    Raises:
        InputError: no references, or a reference without (or with an invalid) object pose.
    """
    from cogpose.checks import view_stats
    from cogpose.geometry.transforms import rotation_error_deg, translation_error

    references = list(references)
    if not references:
        raise InputError("references: give at least one reference view")
    poses = _reference_poses(references)
    results = estimator.estimate_batch([(query, r) for r in references], batch_size=batch_size)
    refs = []
    for i, (ref, T_r_m, res) in enumerate(zip(references, poses, results)):
        T_q_r = np.asarray(res.T, dtype=np.float64)
        refs.append(ReferenceEstimate(index=i, name=getattr(ref, "name", "") or f"reference {i}", score=float(res.score),
                                      T_query_reference=T_q_r, T_query_model=T_q_r @ T_r_m, result=res))
    scores = np.array([r.score for r in refs])
    win = int(np.argmax(scores))  # first of equal scores
    best = refs[win]
    size = view_stats(best.result.points_query).size_mm if len(best.result.points_query) else 0.0
    tol_mm = float(agree_frac) * size
    for r in refs:
        r.rotation_to_winner_deg = float(rotation_error_deg(r.T_query_model[:3, :3], best.T_query_model[:3, :3]))
        r.translation_to_winner_mm = float(translation_error(r.T_query_model[:3, 3], best.T_query_model[:3, 3]))
        r.agrees = r.rotation_to_winner_deg <= agree_deg and r.translation_to_winner_mm <= tol_mm
    agreeing = [r for r in refs if r.agrees]
    order = np.argsort(-scores, kind="stable")
    reason = f"highest score {best.score:.3f} of {len(refs)} reference(s)"
    if len(refs) > 1:
        nxt = refs[int(order[1])]
        reason += f" (next: '{nxt.name}' {nxt.score:.3f})"
    reason += (f"; {len(agreeing) - 1} other(s) agree within {agree_deg:g} deg / {tol_mm:.1f} mm"
               if len(refs) > 1 else "")
    T = best.T_query_model.copy()
    fused = False
    if fuse and len(agreeing) > 1:
        T = fuse_poses([r.T_query_model for r in agreeing], [r.score for r in agreeing])
        for r in agreeing:
            r.fused = True
        fused = True
        reason += f"; pose fused (score-weighted) from {len(agreeing)} references"
    return MultiPoseResult(T_query_model=T, score=best.score, winner=win, reason=reason, references=refs,
                           fused=fused, n_fused=len(agreeing) if fused else 1)
