"""Whether one reference decides a pose: the evidence under the returned pose and the ``ambiguous`` flag.

Two views of an object far apart may share almost no visible surface (the reference sees one side of a box, the
query the other). No correspondence method decides such a pair from one reference: a shape-symmetric flip maps
the reference's surface onto the query's and fits better than the truth, which explains nothing. What the
estimator can see without ground truth, under the pose it returns (:func:`pose_evidence`):

* ``shared_query`` / ``shared_reference``: the share of each view's points with a point of the other view within
  the overlap distance (``max(0.05 x size, 5 mm)``, the definition of the pairs' GT overlap in
  :mod:`cogpose.eval.overlap`, ``size`` the reference cloud's extent as in the verification);
* ``agreement``: how much more alike the appearance features of those matched points are than those of random
  point pairs (mean cosine over the geometric matches minus the mean over all pairs), and the same for the
  points' colours (``colour_agreement``). A flip that lays one textured side onto another fits by shape and not
  by appearance: its agreement is near 0;
* ``chroma_agreement`` / ``chroma_spread``: the same agreement for the points' hues (chromaticity, ``r, g`` of
  ``rgb / (r + g + b)``), which a light's shading leaves alone where it changes the colours from one view to the
  other (the right poses' colours agree little at wide baselines); and how much each view's hues vary (the
  smaller of the two chromaticity standard deviations: a grey or one-coloured object's hues say nothing);
* ``consensus`` / ``consensus_pose`` (:func:`appearance_consensus`): the share of the features' mutual nearest
  neighbours that one rigid motion, the best RANSAC finds / the returned pose, explains: a flip that fits by
  shape is not the motion the appearance agrees on;
* ``runner_up``: the best distinct alternative's verification score over the returned pose's
  (:attr:`PoseResult.alternatives`, at least ``alt_min_deg`` away);
* ``rotation_deg``: the returned pose's relative rotation. Two views less than a few tens of degrees apart are
  where the frozen features match best (docs/FEATURES.md); a pose that close which the feature matches do not
  support is the flip of a shape-symmetric object more often than a right pose.

:func:`assess` turns them into ``(ambiguous, reason)`` with the thresholds ``amb_*`` of
:class:`~cogpose.inference.post.PostConfig`; the defaults are calibrated on the synthetic yardstick
(``benchmarks/bench_wide.py``, docs/RESULTS.md, "Pairs one reference cannot decide"), never on real pairs.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from cogpose.errors import InputError
from cogpose.features.inplane import InPlaneSearch
from cogpose.geometry.transforms import rotation_angle_deg

__all__ = ["pose_evidence", "appearance_consensus", "assess", "chromaticity", "REMEDY"]

#: the reason of the close-pose test of :func:`assess`
CLOSE = "the feature matches do not support a pose this close"

#: the reason of the hue test of :func:`assess`
HUES = "the views' hues do not agree under the pose"

#: what the user can do about an ambiguous pair (the CLI prints it)
REMEDY = "add a reference that sees the query's side of the object (--reference several times)"


def overlap_distance(Q: torch.Tensor) -> float:
    """The evidence's default distance (mm) for points ``Q [M, 3]`` of the reference: ``max(0.05 x size, 5 mm)``,
    ``size`` twice the largest distance from the cloud's centroid (5 mm for an empty cloud)."""
    if len(Q) == 0:
        return 5.0
    Q = Q.double()
    return max(0.05 * float(2 * (Q - Q.mean(0)).norm(dim=-1).max()), 5.0)


def pose_evidence(R: torch.Tensor, t: torch.Tensor, P: torch.Tensor, Q: torch.Tensor,
                  F_p: torch.Tensor | None = None, F_q: torch.Tensor | None = None,
                  tau: float | torch.Tensor | None = None, C_p: torch.Tensor | None = None,
                  C_q: torch.Tensor | None = None) -> dict[str, float]:
    """The module's evidence for ONE pair under the pose ``R [3, 3]``, ``t [3]`` (query -> reference, mm:
    ``q ~= R p + t``).

    Args:
        P: ``[N, 3]`` valid query points, Q: ``[M, 3]`` valid reference points (mm).
        F_p, F_q: ``[N, D]``, ``[M, D]`` appearance features (normalised here; None: no ``agreement``).
        tau: the overlap distance in mm (None: ``max(0.05 x the reference cloud's extent, 5 mm)``).
        C_p, C_q: ``[N, 3]``, ``[M, 3]`` the points' colours (any range; None: no ``colour_agreement``).

    Returns:
        ``{"shared_query", "shared_reference", "shared", "rotation_deg", "agreement", "colour_agreement"}``
        (``shared`` the mean of the two; ``rotation_deg`` the angle of ``R``; ``agreement`` None without features or without matched points; ``colour_agreement``
        ``1 - d_matched / d_random`` of the colours standardised per view (a global gain or offset of one image
        cancels), 0 at chance, 1 when every matched pair has the same colour; None without colours).
    """
    if P.ndim != 2 or P.shape[-1] != 3 or Q.ndim != 2 or Q.shape[-1] != 3:
        raise InputError(f"points: expected P [N, 3] and Q [M, 3], got {tuple(P.shape)} and {tuple(Q.shape)}")
    if len(P) == 0 or len(Q) == 0:
        return {"shared_query": 0.0, "shared_reference": 0.0, "shared": 0.0, "agreement": None, "rotation_deg": None}
    P, Q, R, t = P.double(), Q.double(), R.double().to(P.device), t.double().to(P.device)
    tau = overlap_distance(Q) if tau is None else float(tau)
    D = torch.cdist(P @ R.T + t, Q)  # [N, M]
    d_p, j = D.min(1)
    d_q, _ = D.min(0)
    in_p, in_q = d_p <= tau, d_q <= tau
    out = {"shared_query": float(in_p.double().mean()), "shared_reference": float(in_q.double().mean())}
    out["shared"] = 0.5 * (out["shared_query"] + out["shared_reference"])
    out["rotation_deg"] = float(rotation_angle_deg(R))
    out["agreement"] = None
    if F_p is not None and F_q is not None and bool(in_p.any()):
        fp = torch.nn.functional.normalize(F_p.double(), dim=-1)
        fq = torch.nn.functional.normalize(F_q.double(), dim=-1)
        matched = (fp[in_p] * fq[j[in_p]]).sum(-1).mean()
        chance = fp.mean(0) @ fq.mean(0)  # = the mean cosine over all N x M pairs
        out["agreement"] = float(matched - chance)
    out["colour_agreement"] = out["chroma_agreement"] = out["chroma_spread"] = None
    if C_p is not None and C_q is not None and bool(in_p.any()):
        cp, cq = (_standardise(c.double()) for c in (C_p, C_q))
        d_match = (cp[in_p] - cq[j[in_p]]).norm(dim=-1).mean()
        d_rand = torch.cdist(cp, cq).mean().clamp_min(1e-9)
        out["colour_agreement"] = float(1 - d_match / d_rand)
        hp, hq = (chromaticity(c.double()) for c in (C_p, C_q))
        out["chroma_spread"] = float(min(hp.std(0).norm(), hq.std(0).norm()))
        hp, hq = _standardise(hp), _standardise(hq)
        h_match = (hp[in_p] - hq[j[in_p]]).norm(dim=-1).mean()
        out["chroma_agreement"] = float(1 - h_match / torch.cdist(hp, hq).mean().clamp_min(1e-9))
    return out


def chromaticity(c: torch.Tensor) -> torch.Tensor:
    """Colours ``[N, 3]`` (any range) -> their chromaticity ``[N, 2]`` (``r, g`` of ``rgb / (r + g + b)``): what
    stays of a colour under a white light's shading, which scales all three channels alike. Dark points are
    pulled to grey by a floor of a tenth of the view's mean brightness."""
    c = c.clamp_min(0)
    s = c.sum(-1, keepdim=True)
    floor = 0.1 * s.mean().clamp_min(1e-9)
    return ((c + floor / 3) / (s + floor))[:, :2]


def appearance_consensus(R: torch.Tensor, t: torch.Tensor, P: torch.Tensor, Q: torch.Tensor, F_p: torch.Tensor,
                         F_q: torch.Tensor, tau: float | None = None, iters: int = 300,
                         seed: int = 0) -> dict[str, float | None]:
    """Whether the appearance alone points to a rigid motion, and to this one: ONE pair's mutual nearest
    neighbours of the features, the share of them that the best of ``iters`` rigid motions drawn from three of
    them brings within ``tau`` (``consensus``, pose-free: the RANSAC consensus of
    :class:`cogpose.features.inplane.InPlaneSearch`), and the share that the pose ``R [3, 3]``, ``t [3]``
    (query -> reference, mm) brings within ``tau`` (``consensus_pose``). Two views that share no surface have
    matches that agree on no motion; a shape-symmetric flip is not the motion the matches agree on.

    Args:
        P: ``[N, 3]``, Q: ``[M, 3]`` valid points (mm); F_p ``[N, D]``, F_q ``[M, D]`` their features.
        tau: the distance in mm (None: ``max(0.05 x the reference cloud's extent, 5 mm)``, as in :func:`pose_evidence`).

    Returns:
        ``{"mutual": L / min(N, M), "consensus": .., "consensus_pose": ..}``, shares of the ``L`` mutual
        matches (None when fewer than 3).
    """
    if F_p.shape[0] != P.shape[0] or F_q.shape[0] != Q.shape[0]:
        raise InputError(f"features: F_p {tuple(F_p.shape)} / F_q {tuple(F_q.shape)} do not match the points "
                         f"P {tuple(P.shape)} / Q {tuple(Q.shape)}")  # fmt: skip
    if tau is None:
        tau = overlap_distance(Q)
    search = InPlaneSearch(angles=1, iters=iters, seed=seed)
    m = search.mutual_matches(F_p, F_q)
    L = int(m.shape[0])
    out: dict[str, float | None] = {"mutual": L / max(min(len(P), len(Q)), 1), "consensus": None,
                                    "consensus_pose": None}
    if L < 3:
        return out
    gen = torch.Generator().manual_seed(seed)
    out["consensus"] = search.consensus(P.float(), Q.float(), m, float(tau), gen) / L
    moved = P[m[:, 0]].double() @ R.double().to(P.device).T + t.double().to(P.device)
    out["consensus_pose"] = float(((moved - Q[m[:, 1]].double()).norm(dim=-1) <= tau).double().mean())
    return out


def _standardise(c: torch.Tensor) -> torch.Tensor:
    """Colours ``[N, 3]`` -> zero mean, unit variance per channel over the view's points."""
    return (c - c.mean(0)) / c.std(0).clamp_min(1e-6)


def assess(evidence: dict[str, Any], alternatives: Sequence[dict], min_shared: float, min_colour: float,
           max_runner_up: float, runner_up_colour: float, consensus_runner_up: float = 9.0,
           consensus_colour: float = -1.0, runner_up_consensus: float = -1.0, close_deg: float = 0.0,
           close_consensus: float = -1.0, min_chroma: float = -1.0,
           chroma_spread: float = 0.0) -> tuple[bool, str | None, float | None]:
    """``(ambiguous, reason, runner_up)`` from :func:`pose_evidence`'s ``evidence`` (with
    :func:`appearance_consensus`'s) and the pose's ``alternatives`` (:attr:`PoseResult.alternatives`, the
    returned pose first).

    Reasons, checked in this order:

    * ``"little shared surface"``: ``shared < min_shared``;
    * ``"the views' colours do not agree under the pose"``: ``colour_agreement < min_colour``;
    * ``"the views' hues do not agree under the pose"``: ``chroma_agreement < min_chroma`` where both views' hues
      vary by at least ``chroma_spread`` (a grey or one-coloured object's hues say nothing);
    * ``"a distinct pose fits almost as well"``: ``runner_up >= max_runner_up`` while the appearance agrees less
      than ``runner_up_colour`` (a close runner-up matters when the appearance does not settle it), or
      ``runner_up >= consensus_runner_up`` while it agrees less than ``consensus_colour`` and ``consensus_pose <
      runner_up_consensus`` (a less close one when neither the appearance nor the feature matches settle it); the
      appearance is the hues' agreement (``chroma_agreement``, which a light's shading leaves alone), the colours'
      (``colour_agreement``) where the evidence has no hues;
    * ``"the feature matches do not support a pose this close"``: ``rotation_deg < close_deg`` while
      ``consensus_pose < close_consensus``.

    Missing evidence (no colours, no consensus) does not flag by itself and does not settle a runner-up. The
    defaults of the last seven leave the second runner-up test, the close-pose test and the hue test off.
    """
    runner_up = None
    if len(alternatives) > 1 and float(alternatives[0]["score"]) > 0:
        runner_up = float(alternatives[1]["score"]) / float(alternatives[0]["score"])
    if evidence["shared"] < min_shared:
        return True, "little shared surface", runner_up
    col = evidence.get("colour_agreement")
    if col is not None and col < min_colour:
        return True, "the views' colours do not agree under the pose", runner_up
    hue, spread = evidence.get("chroma_agreement"), evidence.get("chroma_spread")
    if hue is not None and spread is not None and spread >= chroma_spread and hue < min_chroma:
        return True, HUES, runner_up
    cons = evidence.get("consensus_pose")
    rot = evidence.get("rotation_deg")
    close = rot is not None and cons is not None and rot < close_deg and cons < close_consensus
    if runner_up is None:
        return (True, CLOSE, None) if close else (False, None, None)
    settle = hue if hue is not None else col  # what settles a runner-up: the hues, shading-free, else the colours
    if runner_up >= max_runner_up and (settle is None or settle < runner_up_colour):
        return True, "a distinct pose fits almost as well", runner_up
    if (runner_up >= consensus_runner_up and (settle is None or settle < consensus_colour)
            and (cons is None or cons < runner_up_consensus)):
        return True, "a distinct pose fits almost as well", runner_up
    if close:
        return True, CLOSE, runner_up
    return False, None, runner_up
