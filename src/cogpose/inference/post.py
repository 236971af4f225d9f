"""Inference after the network pass: hypotheses, verification and polish (:class:`PostProcessor`).

The network's fine pose is one confidence-weighted solve over its whole plan. The full pipeline instead
(:mod:`cogpose.matching.hypotheses`)

1. gathers candidates: the network's pose, its starting pose, RANSAC-style hypotheses from the fine and coarse
   plans, FPFH hypotheses of the dense clouds and, optionally, a global rotation grid
   (:meth:`PostProcessor.hypotheses`);
2. **verifies** them (:meth:`PostProcessor.verify`): every candidate on the coarse points, the best few on all fine
   points, by the appearance- and visibility-aware score of :func:`~cogpose.matching.hypotheses.score_hypotheses`;
3. **polishes** the best few by point-to-plane ICP on the dense clouds (:meth:`PostProcessor.polish`).

:meth:`PostProcessor.from_network` runs all three on a network pass from scratch (:meth:`PoseEstimator.estimate`);
:meth:`PostProcessor.from_pose` verifies and polishes the two candidates of a pass that started from a given pose
(:meth:`PoseEstimator.refine`, the ``refine_winner`` pass). :class:`PostConfig` holds the options; what was tried
and measured for them is in ``docs/tried/post_processing.md``.

Poses are query -> reference (the network's direction, ``q ~= R p + t``), in mm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.geometry.transforms import invert_rt, make_transform

__all__ = ["PostConfig", "PostProcessor", "PostOutput", "PairCache", "appearance_columns", "dense_clouds",
           "hue_embedding", "point_colours"]


@dataclass(frozen=True)
class PostConfig:
    """Options of the inference after the network pass (defaults: the shipped pipeline)."""

    hypotheses: bool = True  #: RANSAC-style hypotheses from the fine and coarse plans (+ the network's own poses)
    verify: bool = True  #: appearance- and visibility-aware verification (off: plain inlier share, as RANSAC)
    polish: bool = True  #: robust point-to-plane ICP on the observed clouds, from the best hypotheses
    n_hypotheses: int = 256  #: from the fine plan; a quarter as many again from the coarse plan
    geo_hypotheses: int = 256  #: from FPFH matches of the dense clouds (0 = none)
    grid_hypotheses: int = 0  #: rotations spread over SO(3), each ICP-aligned from the centroids (0 = none)
    refit: bool = False  #: re-fit each hypothesis on the matches it explains (LO-RANSAC)
    refit_tol: float = 0.08  #: consensus distance of the re-fit, x object size
    verify_top: int = 16  #: hypotheses re-scored on all fine points (after a first pass on the coarse points)
    #: the first pass on the first this many coarse points of each view (0: all of them; FPS order, so a prefix is
    #: spread over the cloud). 128 of 256 since 2026-12-24: five yardstick draws x seeds 0 / 1, 650 vs 648 and 670
    #: vs 671 of 836 pairs under 10 deg, no bin losing more than one pair on a draw (64: 647 vs 648, a bin losing 2)
    first_points: int = 128
    polish_top: int = 3  #: hypotheses polished; the best after polishing wins
    polish_dense_check: bool = True  #: also take a polish that lowers the score when it fits the dense clouds better
    refine_winner: bool = True  #: run the fine phase once more from the winner; keep it when it scores higher
    #: staged search: the plans' hypotheses are verified and polished first; a winner scoring at least this ends the
    #: search (no FPFH hypotheses, no second fine pass), else the FPFH hypotheses join and all are ranked again, as
    #: without staging (0: one stage; > 1: always both stages, the first stage only recorded, ``extra["plan_stage"]``).
    #: Calibrated 2026-12-18 on the yardstick's seeds 1 and 2 (benchmarks/calibrate_early_exit.py: 0.28 is the lowest
    #: threshold that loses no pair under 10 deg there; one grid step above it for margin), checked on seed 0.
    #: Recalibrated 2026-12-24 for the checkpoint of 0.1.0.dev7: lowest 0.22 on seeds 1 and 2, but the check draw
    #: (seed 0) loses a 60-90 deg pair at every threshold from 0.22 to 0.28 and none at 0.30, the lowest threshold
    #: that loses no pair on any of the three draws: kept (docs/RESULTS.md, speed)
    early_exit: float = 0.30
    #: how the hypotheses' minimal sets are drawn (cogpose.matching.hypotheses.sample_hypotheses): "inverse_cdf"
    #: (draw_triples) or "multinomial" (torch.multinomial): the same law; inverse_cdf is ~17 ms faster per pair on
    #: one thread. Chosen 2026-12-24: other draws change single pairs as much as another estimator seed does, and
    #: over five yardstick draws x two estimator seeds 1319 vs 1317 of 1672 pairs under 10 deg, ycbv_real AR over
    #: seeds 0-5 92.63 vs 92.62 (docs/RESULTS.md, speed)
    sampler: str = "inverse_cdf"
    icp_iters: int = 15  #: ICP steps of the polish
    dense_points: int = 1024  #: points per view for the polish (a fresh sample of the masked depth)
    tau: float = 0.03  #: inlier distance of the verification, x object size (the reference cloud's extent)
    appearance: str = "mnv2_b6_s8"  #: appearance term: "none", "all", a backbone part or parts joined by "+"
    #: with the query's in-plane rolls in the batch (the estimator's ``inplane`` > 1), each hypothesis's appearance
    #: term compares the roll nearest its own in-plane rotation (:func:`~cogpose.matching.hypotheses.roll_index`)
    roll_appearance: bool = True
    #: the points' hues (chromaticity, which a light's shading leaves alone) in the appearance term, with this
    #: weight: the similarity becomes ``(1 - w) cos(features) + w k(hues)``, ``k`` a Gaussian of width
    #: ``hue_width`` in chromaticity (0: off)
    hue_weight: float = 0.0
    hue_width: float = 0.06
    visibility_window: int = 5  #: the free-space test uses the nearest surface in this many pixels (1: the pixel)
    visibility_power: float = 3.0  #: the free-space factor (share of non-violating points) enters to this power
    n_alternatives: int = 4  #: poses reported in PoseResult.alternatives (the winner and distinct runners-up)
    alt_min_deg: float = 30.0  #: a runner-up is reported only this far in rotation from every pose before it
    turned_copies: bool = True  #: add the winner's half turns about the reference's axes to the alternatives
    #: let the best of them replace the winner when it scores higher (made for this alone when the alternatives are
    #: off). Off: nine yardstick draws 1089 vs 1084
    #: of 1342 pairs under 10 deg (7 / 2, p 0.18), ycbv_real cross-scene 22 vs 22 of 40 (2026-12-25): a free gain
    #: too small to tell from chance, so the default stays (docs/FEATURES.md)
    turned_compete: bool = False
    #: pairs of a batch post-processed at once in threads (0: as many as torch's CPU threads; 1: one after another)
    workers: int = 0
    # the ambiguous flag (cogpose.inference.ambiguity), calibrated on the synthetic yardstick, four draws pooled
    # (seeds 0-3 with --opposite 6 --procedural 12, 1856 pairs; benchmarks/calibrate_ambiguity.py: the most
    # low-overlap pairs flagged with <= 10 % of the solved pairs, among the thresholds that flag the box of
    # tests/test_ambiguity.py seen from opposite sides; seed 4 checked after the choice, docs/RESULTS.md). The hue
    # test and the hues settling a runner-up were added and all the thresholds chosen again on 2026-12-25; the
    # first runner-up test came out off (9: never).
    amb_min_shared: float = 0.3  #: flag when the pose explains less than this share of the views' points
    amb_min_colour: float = -1.0  #: flag when the matched points' colours agree less than this (-1: never)
    amb_min_chroma: float = 0.12  #: or when their hues agree less than this over chance (-1: never) ...
    amb_chroma_spread: float = 0.07  #: ... where both views' hues vary at least this much (chromaticity std)
    amb_max_runner_up: float = 9.0  #: flag when a distinct alternative scores this share of the winner (9: never) ...
    amb_runner_up_colour: float = 0.0  #: ... and the matched points' hues (else colours) agree less than this
    amb_consensus_runner_up: float = 0.6  #: or when it scores this share (9: never) ...
    amb_consensus_colour: float = 0.3  #: ... the hues (else colours) agree less than this ...
    amb_runner_up_consensus: float = 0.05  #: ... and the pose explains less than this share of the feature matches
    amb_close_deg: float = 45.0  #: or when the pose turns the views by less than this (deg; 0: never) ...
    amb_close_consensus: float = 0.08  #: ... and explains less than this share of the feature matches

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind = type(f.default)
            if kind is bool:
                if not (isinstance(value, (bool, np.bool_)) or value in (0, 1)):
                    raise InputError(f"post.{f.name}: expected true / false, got {value!r}")
                value = bool(value)
            else:
                try:
                    value = kind(value)
                except (TypeError, ValueError) as exc:
                    raise InputError(f"post.{f.name}: expected a {kind.__name__}, got {value!r}") from exc
            object.__setattr__(self, f.name, value)
        from cogpose.matching.hypotheses import SAMPLERS

        if self.sampler not in SAMPLERS:
            raise InputError(f"post.sampler: expected one of {SAMPLERS}, got {self.sampler!r}")
        if self.first_points < 0:
            raise InputError(f"post.first_points: expected >= 0 (0: all coarse points), got {self.first_points}")
        if self.workers < 0:
            raise InputError(f"post.workers: expected >= 0 (0: torch's CPU threads), got {self.workers}")
        if not 0.0 <= self.hue_weight <= 1.0:
            raise InputError(f"post.hue_weight: expected a weight in [0, 1] (0: off), got {self.hue_weight}")
        if self.hue_width <= 0:
            raise InputError(f"post.hue_width: expected > 0 (a width in chromaticity), got {self.hue_width}")

    @classmethod
    def paper(cls) -> "PostConfig":
        """The paper's inference: no hypotheses, verification or polish (the network's fine pose is the answer)."""
        return cls(hypotheses=False, verify=False, polish=False)

    @classmethod
    def from_overrides(cls, overrides: "PostConfig | Mapping[str, Any] | None" = None,
                       base: "PostConfig | None" = None) -> "PostConfig":
        """``base`` (default: the defaults) with the entries of ``overrides`` (a mapping of field names)."""
        base = base or cls()
        if overrides is None:
            return base
        if isinstance(overrides, PostConfig):
            return overrides
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(overrides) - known
        if unknown:
            raise InputError(f"post: unknown option(s) {sorted(unknown)}; known: {sorted(known)}")
        return dataclasses.replace(base, **dict(overrides))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def active(self) -> bool:
        """Whether anything runs after the network (hypotheses, verification or polish)."""
        return self.hypotheses or self.verify or self.polish

    @property
    def needs_dense(self) -> bool:
        """Whether the views' dense clouds are sampled (the polish and the FPFH hypotheses use them)."""
        return self.polish or (self.hypotheses and self.geo_hypotheses > 0)


def point_colours(batch: dict, side: str, b: int) -> torch.Tensor:
    """Colours ``[N, 3]`` of pair ``b``'s points of ``side`` (``"q"`` / ``"r"``, all of them), from the crop at
    their crop coordinates."""
    img, uv = batch[f"{side}_image"][b], batch[f"{side}_uv"][b]
    u = uv[:, 0].round().long().clamp(0, img.shape[1] - 1)
    v = uv[:, 1].round().long().clamp(0, img.shape[0] - 1)
    return img[v, u].float()


def hue_embedding(colours: torch.Tensor, width: float = 0.06, cells: int = 10) -> torch.Tensor:
    """Colours ``[N, 3]`` (any range) -> unit vectors ``[N, cells * cells]`` whose dot products are a smooth kernel
    of the colours' chromaticities (``r, g`` of ``rgb / (r + g + b)``: Gaussian bumps of ``width`` on a grid over
    ``[0, 1]^2``, normalised): 1 for the same hue at any brightness, near 0 for hues ``> 3 width`` apart."""
    from cogpose.inference.ambiguity import chromaticity

    h = chromaticity(colours.double()).float()  # [N, 2]
    g = (torch.arange(cells, dtype=torch.float32, device=h.device) + 0.5) / cells
    centres = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # [C, 2]
    e = torch.exp(-((h[:, None] - centres[None]) ** 2).sum(-1) / (2 * (width / 2**0.5) ** 2))
    return torch.nn.functional.normalize(e, dim=-1)


def appearance_columns(name: str, backbone: Any, device: torch.device | str = "cpu") -> slice | torch.Tensor | None:
    """The backbone feature columns used by the verification (:attr:`PostConfig.appearance`): a slice, an index
    tensor (for several parts joined by ``+``, e.g. ``"xfeat+mnv2_b6_s8"``: the cosine of the joined, re-normalised
    vector is the mean of the per-part cosines, the parts having equal norms), or None (geometry only)."""
    dim = int(getattr(backbone, "dim", 0))
    if name == "none" or dim == 0:
        return None
    if name == "all":
        return slice(0, dim)
    spans, start = {}, 0
    for part, d in getattr(backbone, "parts", []) or []:
        spans[part] = (start, start + d)
        start += d
    wanted = name.split("+")
    if not all(w in spans for w in wanted):
        return slice(0, dim)  # a backbone without that part: all of its features
    if len(wanted) == 1:
        return slice(*spans[wanted[0]])
    return torch.cat([torch.arange(*spans[w], device=device) for w in wanted])


def dense_clouds(query: Any, reference: Any, n: int, seed: int) -> dict[str, torch.Tensor]:
    """The views' dense clouds for the polish and the FPFH hypotheses: ``{q,r}_dense [n, 3]`` (mm, a random sample
    of the masked depth) and ``{q,r}_dense_valid [n]``."""
    from cogpose.geometry.pointcloud import backproject, random_subsample

    out = {}
    for s, view in (("q", query), ("r", reference)):
        pts, _ = backproject(view.depth, view.K, view.mask)
        # a view's sample depends on the view and the seed only (not on its role), so the same view given twice
        # gives the same points and the polish then recovers the identity exactly
        g = torch.Generator().manual_seed(seed + 7919)
        sub = random_subsample(torch.from_numpy(pts), int(n), generator=g)
        out[f"{s}_dense"], out[f"{s}_dense_valid"] = sub.points.float(), sub.valid
    return out


class PairCache:
    """What the post-processing computes once per pair and reuses across passes (the ``refine_winner`` pass uses
    the same maps as the first): the dense clouds' normals and the nearest-surface depth maps.

    (Computing them in a helper thread while the hypotheses are drawn was measured 2026-12-24 and is not done: with
    torch's two threads on two cores the third thread made `cogpose bench` on ycbv_real slower, 0.227-0.240 instead
    of 0.211-0.213 s per pair.)"""

    def __init__(self, batch: Mapping[str, Any], b: int):
        self.batch, self.b = batch, b
        self._normals: dict[str, torch.Tensor] = {}
        self._surface: dict[tuple[str, int], torch.Tensor] = {}

    @classmethod
    def for_batch(cls, batch: Mapping[str, Any], size: int) -> list["PairCache"]:
        """One cache for each of the ``size`` pairs of ``batch``."""
        return [cls(batch, b) for b in range(size)]

    def dense(self, side: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The dense cloud ``[1, M, 3]`` (mm) and its validity ``[1, M]`` of ``side`` (``"q"`` / ``"r"``)."""
        b = self.b
        return self.batch[f"{side}_dense"][b][None].float(), self.batch[f"{side}_dense_valid"][b][None]

    def normals(self, side: str) -> torch.Tensor:
        """Normals ``[1, M, 3]`` of the dense cloud of ``side``."""
        if side not in self._normals:
            from cogpose.geometry.icp import estimate_normals

            self._normals[side] = estimate_normals(*self.dense(side))
        return self._normals[side]

    def nearest_surface(self, side: str, depth: Any, window: int, device: torch.device) -> torch.Tensor:
        """:func:`~cogpose.matching.hypotheses.nearest_surface` of the ``side`` view's depth."""
        if (side, window) not in self._surface:
            from cogpose.matching.hypotheses import nearest_surface

            self._surface[(side, window)] = nearest_surface(depth, window, device)
        return self._surface[(side, window)]


class PostOutput(NamedTuple):
    """The chosen poses of a batch: ``R [B, 3, 3]``, ``t [B, 3]`` (float64, query -> reference, mm), their
    verification scores ``score [B]`` and per-pair details ``info`` (``hypothesis``, ``n_hypotheses``,
    ``verify_score``) for ``PoseResult.extra``."""

    R: torch.Tensor
    t: torch.Tensor
    score: torch.Tensor
    info: list[dict]


@dataclass
class _Points:
    """One pass's points of ONE pair in mm, valid ones only (fine or coarse phase), and the per-point evidence."""

    p: torch.Tensor  # [N, 3] query points
    q: torch.Tensor  # [M, 3] reference points
    c_p: torch.Tensor  # [N] confidences
    c_q: torch.Tensor  # [M]
    F_p: torch.Tensor | None  # [N, D] unit appearance features (None: geometry only)
    F_q: torch.Tensor | None  # [M, D]


@dataclass
class _Scored:
    """What the staged search's first stage computed for its candidates, reused by the second stage, whose
    candidates are the first stage's followed by the FPFH hypotheses (every score is per candidate, so a reused
    value is the one a fresh computation gives): the scores on the first points of candidates ``[0, len(first))``,
    the fine-point scores by candidate index, and the polish by the candidates it started from."""

    first: torch.Tensor | None = None  # [n] scores on the first (coarse) points
    fine: dict[int, torch.Tensor] = dataclasses.field(default_factory=dict)
    polish: dict[tuple[int, ...], tuple] = dataclasses.field(default_factory=dict)


def _merge(a: tuple, b: tuple) -> tuple:
    """Two candidate pools ``(R [K, 3, 3], t [K, 3], scores [K], sources)`` -> one, best score first."""
    R, t, sc = torch.cat([a[0], b[0].to(a[0])]), torch.cat([a[1], b[1].to(a[1])]), torch.cat([a[2], b[2].to(a[2])])
    order = sc.argsort(descending=True)
    src = list(a[3]) + list(b[3])
    return R[order], t[order], sc[order], [src[int(i)] for i in order]


def _in_mm(stage: Mapping[str, Any], norm: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """A phase's normalised points -> ``P [B, N, 3]``, ``Q [B, M, 3]`` in mm."""
    sc = norm["scale"][:, None, None].float()
    return (stage["P"].float() * sc + norm["center_p"][:, None].float(),
            stage["Q"].float() * sc + norm["center_q"][:, None].float())  # fmt: skip


class PostProcessor:
    """Hypotheses, verification and polish on the network's outputs (module docstring).

    Args:
        config: the options (:class:`PostConfig`).
        appearance: the backbone columns of the appearance term (:func:`appearance_columns`; None: geometry only).
        seed: every call draws its hypotheses from a fresh generator seeded with it (deterministic).
        device: where the results live.
    """

    def __init__(self, config: PostConfig, appearance: slice | torch.Tensor | None = None, seed: int = 0,
                 device: torch.device | str = "cpu"):
        self.config = config
        self.appearance = appearance
        self.seed = int(seed)
        self.device = torch.device(device)
        if self.device.type == "cpu":  # the k-d trees' module, loaded with the model rather than in the first pair
            try:
                import scipy.spatial  # noqa: F401
            except ImportError:  # the core needs only torch + numpy (brute-force neighbours then)
                pass

    # ------------------------------------------------------------------ the two entry points
    def from_network(self, out: Mapping[str, Any], batch: Mapping[str, Any],
                     views: Sequence[tuple[Any, Any]] | None = None,
                     caches: Sequence[PairCache] | None = None) -> PostOutput:
        """Candidates from a network pass from scratch (``out["coarse"]`` present): the network's pose, the coarse
        pose and the hypotheses; verified on the coarse then the fine points; polished.

        Args:
            out: the model's outputs (:class:`cogpose.model.COG`); batch: its input, with ``{q,r}_dense`` and
                ``{q,r}_dense_valid`` clouds for the polish / FPFH hypotheses and ``{q,r}_feats`` for the
                appearance term; views: the ``(query, reference)`` views (depth, K) for the free-space test (None:
                no such test); caches: one :class:`PairCache` per pair, shared with later passes.
        """
        if out.get("coarse") is None:
            raise InputError("out: from_network needs a network pass with a coarse phase (use from_pose)")
        return self._choose(out, batch, views, caches, from_plans=True)

    def from_pose(self, out: Mapping[str, Any], batch: Mapping[str, Any],
                  views: Sequence[tuple[Any, Any]] | None = None,
                  caches: Sequence[PairCache] | None = None) -> PostOutput:
        """Two candidates from a pass that started at a given pose (``out["start"]``: ``R_mm``, ``t_mm``): the fine
        phase's pose (``"network"``) and the start (``"init"``), scored on all fine points, polished. Arguments as
        :meth:`from_network`."""
        if out.get("start") is None or not out.get("fine"):
            raise InputError("out: from_pose needs a fine pass from a given pose (out['start'])")
        return self._choose(out, batch, views, caches, from_plans=False)

    # ------------------------------------------------------------------ the pipeline
    def _choose(self, out, batch, views, caches, from_plans: bool) -> PostOutput:
        fine = out["fine"][-1] if out["fine"] else out["coarse"]
        coarse = out["coarse"] if from_plans else None
        start = coarse if from_plans else out["start"]
        P, Q = _in_mm(fine, out["norm"])
        Pc, Qc = _in_mm(coarse, out["norm"]) if from_plans else (None, None)
        B, dev = P.shape[0], self.device
        caches = caches if caches is not None else PairCache.for_batch(batch, B)
        args = (out, batch, views, caches, from_plans, fine, coarse, start, P, Q, Pc, Qc)
        workers = min(B, self.config.workers if self.config.workers > 0 else torch.get_num_threads())
        if workers > 1:  # the pairs are independent: numpy, scipy and torch release the GIL in their kernels
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=workers) as pool:
                rows = list(pool.map(lambda b: self._one(b, *args), range(B)))
        else:
            rows = [self._one(b, *args) for b in range(B)]
        R_out = torch.stack([r[0].double().to(dev) for r in rows])
        t_out = torch.stack([r[1].double().to(dev) for r in rows])
        s_out = torch.tensor([float(r[2]) for r in rows], dtype=torch.float64, device=dev)
        return PostOutput(R_out, t_out, s_out, [r[3] for r in rows])

    def _one(self, b, out, batch, views, caches, from_plans, fine, coarse, start, P, Q, Pc, Qc):
        """Pair ``b`` of :meth:`_choose` -> (R ``[3, 3]``, t ``[3]``, score, info). Its hypotheses are drawn from
        a generator of its own, seeded with ``seed``: a pair gets the same answer in any batch, at any place."""
        gen = torch.Generator(device="cpu").manual_seed(self.seed)
        vp, vq = fine["valid_p"][b], fine["valid_q"][b]
        q = Q[b][vq]
        size = 2 * (q - q.mean(0)).norm(dim=-1).max().clamp_min(1.0)  # extent of the reference cloud (mm)
        cands_R = [out["R"][b].float()[None], start["R_mm"][b].float()[None]]
        cands_t = [out["t"][b].float()[None], start["t_mm"][b].float()[None]]
        source = ["network", "coarse" if from_plans else "init"]
        o = self.config
        staged = from_plans and o.hypotheses and o.geo_hypotheses > 0 and o.early_exit > 0
        if from_plans and o.hypotheses:
            self.hypotheses(fine, coarse, (P[b], Q[b], Pc[b], Qc[b]), b, size, caches[b], gen,
                            cands_R, cands_t, source, geo=not staged)  # fmt: skip
        F_p, F_q, vis = self._evidence(batch, b, views, caches[b], size)
        pts = _Points(P[b][vp], q, fine["c_p"][b].float()[vp], fine["c_q"][b].float()[vq],
                      None if F_p is None else F_p[..., vp, :], None if F_q is None else F_q[vq])  # fmt: skip
        first = None
        if from_plans:
            vcp, vcq = coarse["valid_p"][b], coarse["valid_q"][b]
            if o.first_points > 0:  # the coarse points are in FPS order: a prefix is spread over the cloud
                vcp = vcp & (torch.arange(len(vcp), device=vcp.device) < o.first_points)
                vcq = vcq & (torch.arange(len(vcq), device=vcq.device) < o.first_points)
            first = _Points(Pc[b][vcp], Qc[b][vcq], coarse["c_p"][b].float()[vcp], coarse["c_q"][b].float()[vcq],
                            None if F_p is None else F_p[..., batch["q_coarse_idx"][b], :][..., vcp, :],
                            None if F_q is None else F_q[batch["r_coarse_idx"][b]][vcq])  # fmt: skip
        tau = o.tau * size
        Rc, tc = torch.cat(cands_R), torch.cat(cands_t)
        memo = _Scored() if staged else None
        order, s2, (best_R, best_t, best_s, won) = self._rank(Rc, tc, source, pts, tau, vis, first, caches[b], size,
                                                              memo)  # fmt: skip
        stage: dict[str, Any] = {}
        if staged:  # the plans' winner is known; the FPFH hypotheses join only when it does not end the search
            # reported as a PoseResult's T: reference -> query, float64
            T = make_transform(*invert_rt(best_R.double(), best_t.double())).cpu().numpy()
            stage = {"score": best_s, "T": T,
                     "exit": o.early_exit <= 1.0 and best_s >= o.early_exit}  # fmt: skip
            if not stage["exit"]:
                self.hypotheses(fine, coarse, (P[b], Q[b], Pc[b], Qc[b]), b, size, caches[b], gen,
                                cands_R, cands_t, source, plans=False)  # fmt: skip
                Rc, tc = torch.cat(cands_R), torch.cat(cands_t)
                order, s2, (best_R, best_t, best_s, won) = self._rank(Rc, tc, source, pts, tau, vis, first, caches[b],
                                                                      size, memo)  # fmt: skip
        pool = (Rc[order], tc[order], s2.sort(descending=True).values, [source[int(i)] for i in order])
        turned_alternatives = o.n_alternatives > 1 and o.turned_copies
        if from_plans and (turned_alternatives or o.turned_compete):
            turned = self.turned_copies(best_R, best_t, pts, tau, vis, cache=caches[b], size=size)
            j = int(turned[2].argmax())
            if o.turned_compete and float(turned[2][j]) > best_s:  # a half turn of the winner scores higher: it wins
                best_R, best_t, best_s, won = turned[0][j], turned[1][j], float(turned[2][j]), f"{won}>{turned[3][j]}"
            if turned_alternatives:
                pool = _merge(pool, turned)
        alts = self.alternatives(*pool, (best_R, best_t, best_s, won))
        info = {"hypothesis": won, "n_hypotheses": int(len(Rc)), "verify_score": best_s, "alternatives": alts}
        if stage:
            info["plan_stage"] = stage
        return best_R, best_t, best_s, info

    def _rank(self, Rc, tc, source, pts, tau, vis, first, cache, size, memo: _Scored | None = None):
        """Verify candidates ``Rc [H, 3, 3]``, ``tc [H, 3]`` (:meth:`verify`) and polish the best (:meth:`polish`):
        ``(order, scores, (R, t, score, source) of the winner)``. ``memo``: scores and polishes of a previous call
        on a prefix of these candidates (read and extended)."""
        order, s2 = self.verify(Rc, tc, pts, tau, vis, first, memo)
        best_R, best_t, best_s, won = Rc[order[0]], tc[order[0]], float(s2.max()), source[int(order[0])]
        if self.config.polish:
            polished = self.polish(Rc, tc, order, (best_R, best_t, best_s), pts, tau, vis, cache, size, memo)
            if polished is not None:
                best_R, best_t, best_s, j = polished
                won = source[int(order[j])] + "+icp"
        return order, s2, (best_R, best_t, best_s, won)

    def hypotheses(self, fine: Mapping[str, Any], coarse: Mapping[str, Any], points: tuple[torch.Tensor, ...],
                   b: int, size: torch.Tensor, cache: PairCache, gen: torch.Generator,
                   cands_R: list, cands_t: list, source: list, plans: bool = True, geo: bool = True) -> None:
        """Append pair ``b``'s hypotheses (``R [H, 3, 3]``, ``t [H, 3]``) and their sources to the candidate lists:
        from the fine and the coarse plan (``plans``), from FPFH matches and the rotation grid (``geo``; as
        configured). ``points``: the pair's fine and coarse points in mm ``(P [N, 3], Q [M, 3], Pc, Qc)``. Drawn from
        ``gen`` in that order, so plans then geo in two calls give the hypotheses of one call."""
        from cogpose.matching.hypotheses import fpfh_hypotheses, grid_hypotheses, plan_hypotheses

        o = self.config
        P, Q, Pc, Qc = points
        refit_tol = o.refit_tol * size if o.refit else None
        plan_sets = ((fine, P, Q, o.n_hypotheses, "ransac_fine"),
                     (coarse, Pc, Qc, max(o.n_hypotheses // 4, 1), "ransac_coarse")) if plans else ()  # fmt: skip
        for st, pp, qq, nh, name in plan_sets:
            got = plan_hypotheses(pp, qq, st["M_pq"][b], st["c_p"][b], st["valid_p"][b], st["valid_q"][b], nh, size,
                                  generator=gen, refit_tol=refit_tol, sampler=o.sampler)  # fmt: skip
            if got is not None:
                cands_R.append(got[0])
                cands_t.append(got[1])
                source += [name] * nh
        if o.geo_hypotheses > 0 and geo:
            (dp, dpv), (dq, dqv) = cache.dense("q"), cache.dense("r")
            got = fpfh_hypotheses(dp, dpv, cache.normals("q"), dq, dqv, cache.normals("r"), size, o.geo_hypotheses,
                                  generator=gen, sampler=o.sampler)  # fmt: skip
            if got is not None:
                cands_R.append(got[0])
                cands_t.append(got[1])
                source += ["fpfh"] * len(got[0])
        if o.grid_hypotheses > 0 and geo:
            (dp, dpv), (dq, dqv) = cache.dense("q"), cache.dense("r")
            Rg, tg = grid_hypotheses(dp[0], dpv[0], dq, dqv, cache.normals("r"), size, o.grid_hypotheses)
            cands_R.append(Rg)
            cands_t.append(tg)
            source += ["grid"] * len(Rg)

    def _evidence(self, batch, b: int, views, cache: PairCache, size: torch.Tensor):
        """Pair ``b``'s appearance features ``F_p [N, D]``, ``F_q [M, D]`` (all fine points; None: geometry only) and
        the free-space inputs of :func:`~cogpose.matching.hypotheses.score_hypotheses` (None without views)."""
        if not self.config.verify:
            return None, None, None
        F_p = F_q = vis = None
        sl = self.appearance
        if sl is not None:  # geometry-only models (feat_dim 0) verify by geometry alone
            rolls = batch.get("q_feats_rolls") if self.config.roll_appearance else None
            q_feats = batch["q_feats"][b] if rolls is None else rolls[b]  # [N, D] or [K, N, D]
            F_p = torch.nn.functional.normalize(q_feats.float()[..., sl], dim=-1)
            F_q = torch.nn.functional.normalize(batch["r_feats"][b].float()[:, sl], dim=-1)
            w = self.config.hue_weight
            if w > 0 and "q_image" in batch and "q_uv" in batch:
                h_p = hue_embedding(point_colours(batch, "q", b), self.config.hue_width)
                h_q = hue_embedding(point_colours(batch, "r", b), self.config.hue_width)
                if F_p.ndim == 3:
                    h_p = h_p[None].expand(F_p.shape[0], -1, -1)
                F_p = torch.cat([(1 - w) ** 0.5 * F_p, w**0.5 * h_p.to(F_p)], -1)
                F_q = torch.cat([(1 - w) ** 0.5 * F_q, w**0.5 * h_q.to(F_q)], -1)
        if views is not None:
            qv, rv = views[b]
            win, dev = self.config.visibility_window, self.device
            vis = {
                "q_depth": cache.nearest_surface("q", qv.depth, win, dev),
                "q_K": torch.as_tensor(np.asarray(qv.K), dtype=torch.float32, device=dev),
                "r_depth": cache.nearest_surface("r", rv.depth, win, dev),
                "r_K": torch.as_tensor(np.asarray(rv.K), dtype=torch.float32, device=dev),
                "margin": torch.clamp(0.05 * size, min=8.0),
                "power": self.config.visibility_power,
            }
        return F_p, F_q, vis

    def verify(self, R: torch.Tensor, t: torch.Tensor, pts: _Points, tau: torch.Tensor, vis: dict | None,
               first: _Points | None = None, memo: _Scored | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rank candidates ``R [H, 3, 3]``, ``t [H, 3]``: with ``first`` (the coarse points) every candidate is
        scored there and the ``verify_top`` best again on the fine points ``pts``; without, all on ``pts``.
        ``memo``: scores of a previous call whose candidates were a prefix of these; only the others are scored.

        Returns the candidate indices best first ``[K]`` and their fine-point scores ``[K]`` (in candidate order)."""
        from cogpose.matching.hypotheses import score_hypotheses

        if first is not None:
            n0 = 0 if memo is None or memo.first is None else len(memo.first)
            if n0 < len(R):
                s1 = score_hypotheses(R[n0:], t[n0:], first.p, first.q, first.c_p, first.c_q, first.F_p, first.F_q,
                                      tau, vis)  # fmt: skip
                s1 = torch.cat([memo.first, s1]) if n0 else s1
            else:  # no new candidates (no FPFH hypothesis could be drawn)
                s1 = memo.first
            if memo is not None:
                memo.first = s1
            top = s1.topk(min(self.config.verify_top, len(s1))).indices
        else:
            top = torch.arange(len(R), device=R.device)
        if memo is None:
            s2 = score_hypotheses(R[top], t[top], pts.p, pts.q, pts.c_p, pts.c_q, pts.F_p, pts.F_q, tau, vis)
        else:
            ids = [int(i) for i in top]
            new = [k for k, i in enumerate(ids) if i not in memo.fine]
            if new:
                sel = top[new]
                got = score_hypotheses(R[sel], t[sel], pts.p, pts.q, pts.c_p, pts.c_q, pts.F_p, pts.F_q, tau, vis)
                memo.fine.update({ids[k]: v for k, v in zip(new, got)})
            s2 = torch.stack([memo.fine[i] for i in ids])
        return top[s2.argsort(descending=True)], s2

    def alternatives(self, R: torch.Tensor, t: torch.Tensor, scores: torch.Tensor, source: Sequence[str],
                     best: tuple) -> list[dict]:
        """The winner ``best = (R, t, score, source)`` and the best-scored candidates ``R [K, 3, 3]``, ``t [K, 3]``
        (``scores [K]`` best first, ``source`` their names) whose rotation is at least ``alt_min_deg`` from every pose
        kept before them, up to ``n_alternatives`` poses in all, best first:
        ``[{"R", "t" (query -> reference, float64 numpy), "score", "source"}]``."""
        from cogpose.geometry.transforms import rotation_angle_deg

        o = self.config
        kept = [best[0].double()]
        out = [{"R": best[0].double().cpu().numpy(), "t": best[1].double().cpu().numpy(), "score": float(best[2]),
                "source": best[3]}]  # fmt: skip
        for i in range(len(R)):
            if len(out) >= o.n_alternatives:
                break
            Ri = R[i].double()
            gap = rotation_angle_deg(torch.stack(kept).transpose(-1, -2) @ Ri)
            if bool((gap >= o.alt_min_deg).all()):
                kept.append(Ri)
                out.append({"R": Ri.cpu().numpy(), "t": t[i].double().cpu().numpy(), "score": float(scores[i]),
                            "source": source[i]})  # fmt: skip
        return out

    def turned_copies(self, R: torch.Tensor, t: torch.Tensor, pts: _Points, tau: torch.Tensor, vis: dict | None,
                      cache: PairCache, size: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list]:
        """The pose ``R [3, 3]``, ``t [3]`` followed by a half turn of the reference's points about each principal
        axis of the reference cloud (through its centroid), ICP-aligned on the dense clouds and scored like every
        candidate: ``(R [3, 3, 3], t [3, 3], scores [3], sources)``.

        A shape-symmetric object (a box, a bottle) seen from two sides fits such a turned copy about as well as the
        pose itself: then only the appearance tells them apart, and :mod:`cogpose.inference.ambiguity` reads the
        runner-up's score. The hypotheses rarely hold such a copy (they come from the same matches). Only for a
        pass from scratch (:meth:`from_network`), with at most 8 ICP steps (they serve the alternatives; with
        :attr:`PostConfig.turned_compete` one that scores higher than the winner is returned instead)."""
        from cogpose.geometry.icp import icp_point_to_plane
        from cogpose.matching.hypotheses import score_hypotheses

        q = pts.q.double()
        C = q.mean(0)
        _, V = torch.linalg.eigh((q - C).T @ (q - C))
        A = 2 * V.T[:, :, None] * V.T[:, None, :] - torch.eye(3, dtype=q.dtype, device=q.device)  # [3, 3, 3]
        R0 = A @ R.double()
        t0 = (A @ (t.double() - C)[:, None])[..., 0] + C
        (dp, dpv), (dq, dqv) = cache.dense("q"), cache.dense("r")
        res = icp_point_to_plane(
            dp.expand(3, -1, -1), dq.expand(3, -1, -1), cache.normals("r").expand(3, -1, -1), R0, t0,
            max_dist=0.1 * size, min_dist=torch.clamp(0.01 * size, min=2.0), iters=min(self.config.icp_iters, 8),
            src_valid=dpv.expand(3, -1), dst_valid=dqv.expand(3, -1),
        )  # fmt: skip
        sc = score_hypotheses(res.R.to(R.dtype), res.t.to(R.dtype), pts.p, pts.q, pts.c_p, pts.c_q, pts.F_p, pts.F_q,
                              tau, vis)  # fmt: skip
        return res.R.to(R.dtype), res.t.to(R.dtype), sc, ["turned"] * 3

    def polish(self, R: torch.Tensor, t: torch.Tensor, order: torch.Tensor, best: tuple, pts: _Points,
               tau: torch.Tensor, vis: dict | None, cache: PairCache, size: torch.Tensor, memo: _Scored | None = None):
        """ICP (point-to-plane, dense clouds) from the ``polish_top`` best candidates; the best polished pose by
        score is taken when it keeps the score within 80 % of the winner's ``best = (R, t, score)`` or, with
        ``polish_dense_check``, when it fits the dense clouds better.

        ``memo``: polishes of a previous call; one from the same candidates is reused.

        Returns ``(R, t, score, j)`` of the taken polish (``j``: its rank in ``order``) or None."""
        from cogpose.geometry.icp import icp_point_to_plane
        from cogpose.matching.hypotheses import score_hypotheses

        o = self.config
        k = min(o.polish_top, len(order))
        ids = order[:k]
        (dp, dpv), (dq, dqv) = cache.dense("q"), cache.dense("r")
        key = tuple(int(i) for i in ids)
        if memo is not None and key in memo.polish:
            res_R, res_t, s3 = memo.polish[key]
        else:
            res = icp_point_to_plane(
                dp.expand(k, -1, -1), dq.expand(k, -1, -1), cache.normals("r").expand(k, -1, -1), R[ids], t[ids],
                max_dist=0.1 * size, min_dist=torch.clamp(0.01 * size, min=2.0), iters=o.icp_iters,
                src_valid=dpv.expand(k, -1), dst_valid=dqv.expand(k, -1),
            )  # fmt: skip
            res_R, res_t = res.R, res.t
            s3 = score_hypotheses(res_R, res_t, pts.p, pts.q, pts.c_p, pts.c_q, pts.F_p, pts.F_q, tau, vis)
            if memo is not None:
                memo.polish[key] = (res_R, res_t, s3)
        j = int(s3.argmax())
        best_R, best_t, best_s = best
        # a polish that clearly lowers the score is not taken (ICP slides away at small overlaps); one that keeps it
        # about level is (it is the more precise pose)
        take = float(s3[j]) >= 0.8 * best_s
        if not take and o.polish_dense_check:
            # the winner's score on the fine points is biased upwards (the best of hundreds of hypotheses on those
            # very points), so the polish is also taken when it fits the dense clouds (an independent sample) better
            # by geometry and free space only, what ICP optimises
            dp0, dq0 = dp[0][dpv[0]], dq[0][dqv[0]]
            one_p, one_q = dp0.new_ones(len(dp0)), dq0.new_ones(len(dq0))
            g = score_hypotheses(torch.stack([best_R, res_R[j]]), torch.stack([best_t, res_t[j]]), dp0, dq0,
                                 one_p, one_q, None, None, tau, vis)  # fmt: skip
            take = bool(g[1] > g[0])
        if not take:
            return None
        return res_R[j], res_t[j], float(s3[j]), j
