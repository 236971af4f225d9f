"""The inference API: :class:`PoseEstimator`, the composition of the model, its backbone and the post-processing.

Typical use::

    est = PoseEstimator.from_pretrained()            # the checkpoint shipped in cogpose/assets
    res = est.estimate(RGBDView.from_folder("query"), RGBDView.from_folder("reference"))
    res.T, res.score  # 4x4 reference camera -> query camera (mm): x_q = R x_r + t; score in [0, 1]

The network estimates query -> reference (paper convention, ``q ~= R p + t`` in column form); the estimator
returns the inverse, reference -> query (docs/ARCHITECTURE.md), so that the object pose in the query camera is
``T_q_model = res.T @ T_r_model``.

``score``: the post-processing's verification score (:mod:`cogpose.inference.post`; with ``pipeline="paper"`` the
network's pose score, :func:`cogpose.model.cog.pose_score`). The parts live in :mod:`cogpose.inference`.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from cogpose.data.validation import check_view
from cogpose.device import resolve_device
from cogpose.errors import InputError
from cogpose.features.common import backbone_features
from cogpose.features.inplane import InPlaneSearch
from cogpose.inference.checkpoint import (CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_VERSION,  # noqa: F401 (re-exported)
                                         DEFAULT_CHECKPOINT, SAMPLING_KEYS, checkpoint_sampling, load_checkpoint,
                                         load_model, read_checkpoint_info, resolve_checkpoint, save_checkpoint,
                                         shipped_checkpoints)
from cogpose.inference.post import PairCache, PostConfig, PostProcessor, appearance_columns, dense_clouds
from cogpose.inference.result import PoseResult, results_from_outputs

__all__ = [
    "PoseResult", "PoseEstimator", "PostConfig", "save_checkpoint", "load_checkpoint", "read_checkpoint_info",
    "resolve_checkpoint", "shipped_checkpoints", "checkpoint_sampling", "DEFAULT_CHECKPOINT", "DEFAULT_POST",
    "CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "SAMPLING_KEYS", "PIPELINES",
]  # fmt: skip

#: the post-processing defaults as a read-only mapping (:class:`~cogpose.inference.post.PostConfig`)
DEFAULT_POST: Mapping[str, Any] = MappingProxyType(PostConfig().to_dict())
PIPELINES = ("full", "paper")
#: keyword arguments of :meth:`PoseEstimator.from_pretrained` that configure the estimator, not the model
_ESTIMATOR_KEYS = ("n_fine", "n_coarse", "image_size", "seed", "refine_iters", "autocast", "backbone_opts", "name",
                   "pipeline", "post", "inplane", "inplane_network", "novel_views")


class PoseEstimator:
    """COG inference: two masked RGB-D views -> :class:`PoseResult`.

    Args:
        model: a :class:`cogpose.model.COG` (trained or not).
        backbone: the feature backbone (``cogpose.features.build_backbone``); ``None`` builds ``"none"`` when the
            model uses no features (``feat_dim = 0``), else the default backbone.
        device: ``None`` keeps the model's device; otherwise model and backbone are moved there.
        n_fine, n_coarse: points per cloud (paper: 1024 / 256). image_size: crop size given to the backbone.
        seed: the point sampling of every call uses a fresh ``torch.Generator`` seeded with it (deterministic).
        refine_iters: fine-phase passes (default: the model conf's ``refine_iters``, paper t = 1).
        autocast: fp16 mixed precision on CUDA for the backbone and the transformers (OT, SVD and score stay
            float32); ignored on CPU.
        pipeline: ``"full"`` (default: the network, then hypotheses, verification and polish,
            :mod:`cogpose.inference.post`) or ``"paper"`` (exactly the paper's inference: one coarse and one fine
            pass, the fine pose is the answer: :meth:`PostConfig.paper`).
        post: a :class:`PostConfig` or overrides of its defaults (e.g. ``{"polish": False}``).
        inplane: in-plane rotation search (:class:`cogpose.features.inplane.InPlaneSearch`): the query crop is
            described at this many rotations (1 = off: the query as it is); the verification compares each
            hypothesis with the rotation nearest its own roll (:attr:`PostConfig.roll_appearance`), and with
            ``inplane_network`` the network is given the rotation whose matches to the reference agree on one pose.
        inplane_network: see ``inplane``.
        novel_views: describe the reference from novel viewpoints
            (:class:`cogpose.features.novel_view.NovelViewSearch`): ``True`` (its defaults), ``"refine"`` (also its
            refinement by the query's camera), a mapping of its options or an instance; ``False`` (default): off.
            The reference is re-rendered at a grid of viewpoints and described there once (cached for the last
            few references: its points are then drawn with their own seeded generator, alike for every query);
            per pair the network and the verification get the query's masked features and the reference's at the
            rendering whose matches agree on one motion (``extra["novel_view"]``). Adds ~2 s per new reference
            and ~0.1 s per pair on one CPU thread (docs/FEATURES.md); not with ``inplane``.
    """

    #: how many references' novel views are kept (a reference's renderings serve all its queries)
    novel_cache_size = 4

    name = "cog"

    def __init__(self, model: torch.nn.Module, backbone: torch.nn.Module | None = None, device: Any = None,
                 n_fine: int = 1024, n_coarse: int = 256, image_size: int = 224, seed: int = 0,
                 refine_iters: int | None = None, autocast: bool = True, backbone_name: str | None = None,
                 checkpoint: str | Path | None = None, pipeline: str = "full",
                 post: PostConfig | Mapping[str, Any] | None = None, inplane: int = 1,
                 inplane_network: bool = True, novel_views: Any = False):  # fmt: skip
        feat_dim = int(model.conf.feat_dim)
        if backbone is None:
            from cogpose.features import build_backbone

            backbone_name = backbone_name or ("none" if feat_dim == 0 else "xfeat_mnv2")
            backbone = build_backbone(backbone_name)
        bdim = int(getattr(backbone, "dim", 0))
        if bdim != feat_dim:
            raise InputError(f"backbone: gives {bdim}-dimensional features but the model expects feat_dim={feat_dim}")
        if device is None:
            p = next(model.parameters(), None)
            self.device = p.device if p is not None else torch.device("cpu")
        else:
            self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.backbone = backbone.to(self.device).eval()
        self.backbone_name = backbone_name or getattr(backbone, "name", type(backbone).__name__)
        self.checkpoint = None if checkpoint is None else str(checkpoint)
        if n_coarse > n_fine:
            raise InputError(f"n_coarse: {n_coarse} exceeds n_fine={n_fine}")
        self.n_fine, self.n_coarse, self.image_size = int(n_fine), int(n_coarse), int(image_size)
        self.seed, self.refine_iters, self.autocast = int(seed), refine_iters, bool(autocast)
        if pipeline not in PIPELINES:
            raise InputError(f"pipeline: expected one of {PIPELINES}, got {pipeline!r}")
        self.pipeline = pipeline
        self.post = PostConfig.from_overrides(post)
        self.inplane = InPlaneSearch(angles=int(inplane), seed=self.seed)
        self.inplane_network = bool(inplane_network)
        self.novel = self._novel_search(novel_views)
        if self.novel is not None and feat_dim == 0:
            raise InputError("novel_views: the model uses no image features (feat_dim = 0): nothing to render for")
        if self.novel is not None and self.inplane.angles > 1:
            raise InputError("novel_views: not with inplane > 1 (the renderings have their own rolls)")
        self._novel_cache: list[tuple[Any, bytes, Any]] = []  # (reference view, its points' key, NovelViews)
        if pipeline == "paper":  # the paper's inference whatever the overrides say
            self.post = dataclasses.replace(self.post, hypotheses=False, verify=False, polish=False)
        appearance = appearance_columns(self.post.appearance, self.backbone, self.device)
        #: the hypotheses, verification and polish after the network (public: the trainer's pseudo poses use it)
        self.postprocessor = PostProcessor(self.post, appearance, seed=self.seed, device=self.device)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pretrained(cls, path: str | Path | None = None, device: Any = None, **overrides: Any) -> "PoseEstimator":
        """Load a checkpoint (default: :data:`DEFAULT_CHECKPOINT`, shipped in the package). ``path`` may also be
        the name of a known checkpoint (:func:`shipped_checkpoints`, e.g. ``"cog_unsupervised"``).

        ``overrides``: estimator options (``n_fine``, ``n_coarse``, ``image_size``, ``seed``, ``refine_iters``,
        ``autocast``, ``backbone_opts``, ``pipeline``, ``post``) and model conf overrides (nested dicts merged into
        the stored conf, e.g. ``matching={"sinkhorn_iters": 4}``; entries that change layer shapes fail to load).
        """
        dev = resolve_device(device)
        est_opts = {k: overrides.pop(k) for k in list(overrides) if k in _ESTIMATOR_KEYS}
        est_opts.pop("name", None)
        loaded = load_model(path, overrides, est_opts.pop("backbone_opts", None))
        est_opts = {**loaded.sampling, **est_opts}  # the checkpoint's default sampling; explicit options win
        return cls(loaded.model, loaded.backbone, device=dev, backbone_name=loaded.backbone_name,
                   checkpoint=loaded.path, **est_opts)

    @classmethod
    def untrained(cls, path: str | Path | None = None, device: Any = None, init_seed: int = 0,
                  **overrides: Any) -> "PoseEstimator":
        """The network of a checkpoint (default: the shipped one) with fresh random weights (``init_seed``), the
        same backbone and sampling: the "is training doing anything" control of the benchmarks."""
        from cogpose.model import COG

        est = cls.from_pretrained(path, device=device, **overrides)
        conf = copy.deepcopy(est.model.conf_dict)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(init_seed))
            model = COG(conf)
        est.model = model.to(est.device).eval()
        est.name = "cog_untrained"
        return est

    def _novel_search(self, option: Any):
        """The :class:`NovelViewSearch` of the ``novel_views`` option (None: off)."""
        from cogpose.features.novel_view import NovelViewSearch

        if isinstance(option, NovelViewSearch) or option is None or option is False:
            return option or None
        if option is True or option == "refine":
            return NovelViewSearch(refine=option == "refine", image_size=self.image_size, seed=self.seed)
        if isinstance(option, Mapping):
            return NovelViewSearch(**{"image_size": self.image_size, "seed": self.seed, **option})
        raise InputError(f"novel_views: expected a bool, 'refine', a mapping of NovelViewSearch options or one, "
                         f"got {option!r}")  # fmt: skip

    def _novel_features(self, batch: dict, views: Sequence[tuple[Any, Any]]) -> tuple[torch.Tensor, torch.Tensor, list]:
        """Every pair's query and reference features from the novel views of its reference
        (:meth:`NovelViewSearch.pair_features`, the references' renderings cached): ``[B, N, D]``, ``[B, M, D]`` and
        per pair the choice (``candidate``, ``support``, ``tilt_deg``, ``refined``)."""
        qf, rf, infos = [], [], []
        for b, (qv, rv) in enumerate(views):
            key = b"".join(batch[k][b].cpu().numpy().tobytes() for k in ("r_points", "r_valid"))
            # the cache holds the view itself: an ``is`` test, and the view cannot be freed and its id reused
            hit = next((e[2] for e in self._novel_cache if e[0] is rv and e[1] == key), None)
            fq, fr, info = self.novel.pair_features(self.backbone, qv, rv, batch["q_points"][b], batch["q_pix"][b],
                                                    batch["q_valid"][b], batch["r_points"][b], batch["r_pix"][b],
                                                    batch["r_valid"][b], views=hit)  # fmt: skip
            if hit is None:
                self._novel_cache = [(rv, key, info["views"]), *self._novel_cache][: self.novel_cache_size]
            info.pop("views")
            qf.append(fq)
            rf.append(fr)
            infos.append({**info, "cached": hit is not None})
        return torch.stack(qf), torch.stack(rf), infos

    # ------------------------------------------------------------------ inference steps
    def _autocast(self):
        if self.device.type == "cuda" and self.autocast:
            # fp16 rather than bf16: its 10-bit mantissa keeps cos(G) / tau (tau = 0.01) accurate; the OT, the SVD
            # and the score run in float32 inside the model anyway
            return torch.autocast("cuda", dtype=torch.float16)
        return torch.autocast("cpu", enabled=False)

    def prepare(self, query: Any, reference: Any) -> dict:
        """One pair's network input (sampled points, crops; the dense clouds when the post-processing uses them)."""
        from cogpose.data.sampling import make_pair_sample

        check_view(query, "query")
        check_view(reference, "reference")
        gen = torch.Generator().manual_seed(self.seed)
        # with novel views the reference is drawn alike for every query (its renderings are cached)
        r_gen = torch.Generator().manual_seed(self.seed) if self.novel is not None else None
        sample = make_pair_sample(query, reference, self.n_fine, self.n_coarse, self.image_size, generator=gen,
                                  reference_generator=r_gen)
        if self.post.needs_dense:
            sample.update(dense_clouds(query, reference, self.post.dense_points, self.seed))
        return sample

    def _refine_winner(self, batch: dict, chosen, views, caches, iters: int | None):
        """The fine phase once more from each pair's winner; its pose replaces the winner where it scores higher
        (not for pairs whose search ended early, ``post.early_exit``)."""
        R_rq, t_rq, scores, info = chosen
        todo = [b for b in range(len(R_rq)) if not info[b].get("plan_stage", {}).get("exit", False)]
        if not todo:
            return chosen
        with self._autocast():
            out2 = self.model(batch, refine_iters=iters, init=(R_rq, t_rq))
        out2["start"] = {"R_mm": R_rq, "t_mm": t_rq}
        R_ref, t_ref, s_ref, info_ref = self.postprocessor.from_pose(out2, batch, views, caches)
        for b in todo:
            if float(s_ref[b]) > float(scores[b]):
                R_rq[b], t_rq[b], scores[b] = R_ref[b], t_ref[b], s_ref[b]
                keep = {k: info[b][k] for k in ("alternatives", "plan_stage") if k in info[b]}  # the first pass's
                info[b] = {**info_ref[b], "hypothesis": f"{info[b]['hypothesis']}>{info_ref[b]['hypothesis']}", **keep}
        return R_rq, t_rq, scores, info

    @torch.inference_mode()
    def _run(self, samples: Sequence[dict], t_pre: float, views: Sequence[tuple[Any, Any]] | None = None,
             init: tuple[torch.Tensor, torch.Tensor] | None = None) -> list[PoseResult]:
        """The network (+ post) on prepared samples. ``init``: starting poses query -> reference (mm, ``R [B, 3, 3]``,
        ``t [B, 3]``): the coarse phase is skipped and the fine phase starts there (:meth:`refine`)."""
        dev, B = self.device, len(samples)
        batch = {k: torch.stack([s[k] for s in samples]).to(dev) for k in samples[0] if torch.is_tensor(samples[0][k])}
        marks: dict[str, float] = {}

        def timer(stage: str) -> None:
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            marks[stage] = time.perf_counter()

        timer("start")
        novel_info: list[dict] | None = None
        with self._autocast():
            if self.novel is not None:  # both views' features from the reference's novel views
                if views is None:
                    raise InputError("novel_views: the views of each pair are needed")
                q_f, r_f, novel_info = self._novel_features(batch, views)
                batch["q_feats"], batch["r_feats"] = q_f.to(dev).float(), r_f.to(dev).float()
            else:
                feats = backbone_features(self.backbone, torch.cat([batch["q_image"], batch["r_image"]], 0),
                                          torch.cat([batch["q_uv"], batch["r_uv"]], 0),
                                          torch.cat([batch["q_points"], batch["r_points"]], 0),
                                          torch.cat([batch["q_valid"], batch["r_valid"]], 0))  # fmt: skip
                batch["q_feats"], batch["r_feats"] = feats[:B].float(), feats[B:].float()
                if self.inplane.angles > 1:  # the query at every in-plane rotation; the network's is the chosen one
                    rolls = self.inplane.describe(self.backbone, batch["q_image"], batch["q_uv"], batch["q_points"],
                                                  batch["q_valid"], first=batch["q_feats"])  # [K, B, N, D]  # fmt: skip
                    batch["q_feats_rolls"] = rolls.transpose(0, 1)
                    if self.inplane_network:
                        k, _ = self.inplane.choose(rolls, batch["r_feats"], batch["q_points"], batch["r_points"],
                                                   batch["q_valid"], batch["r_valid"])  # fmt: skip
                        batch["q_feats"] = self.inplane.pick(rolls, k)
            timer("features")
            # fine passes when starting from a given pose (init, refine_winner): at least one
            iters_from_pose = None if self.refine_iters is None else max(1, int(self.refine_iters))
            if init is None:
                out = self.model(batch, refine_iters=self.refine_iters, timer=timer)
            else:
                init = (init[0].to(dev).double(), init[1].to(dev).double())
                out = self.model(batch, refine_iters=iters_from_pose, timer=timer, init=init)
                out["start"] = {"R_mm": init[0], "t_mm": init[1]}  # stands in for the coarse pose after the network
            scores = self.model.score(out)
        timer("network")
        chosen = (out["R"].double(), out["t"].double(), scores, [{} for _ in range(B)])  # query -> reference
        if self.post.active:
            caches = PairCache.for_batch(batch, B)
            post = self.postprocessor.from_network if init is None else self.postprocessor.from_pose
            chosen = post(out, batch, views, caches)
            if self.post.refine_winner and init is None:
                chosen = self._refine_winner(batch, chosen, views, caches, iters_from_pose)
        timer("post")
        t0, t1, t2 = marks["start"], marks["features"], marks["network"]
        timings = {"preprocess": t_pre / B, "features": (t1 - t0) / B, "coarse": (marks.get("coarse", t2) - t1) / B,
                   "fine": (t2 - marks.get("coarse", t1)) / B, "post": (marks["post"] - t2) / B}  # fmt: skip
        timings["total"] = sum(timings.values())
        R_rq, t_rq, scores, post_info = chosen
        if novel_info is not None:
            post_info = [{**p, "novel_view": n} for p, n in zip(post_info, novel_info)]
        return results_from_outputs(out, batch, R_rq, t_rq, scores, post_info, timings, post=self.post,
                                    appearance=self.postprocessor.appearance, device=str(dev), pipeline=self.pipeline)

    # ------------------------------------------------------------------ public calls
    def estimate(self, query: Any, reference: Any) -> PoseResult:
        """Pose of the reference camera in the query camera from two masked views of the same object; a query
        without a mask is searched for the reference's object first (:func:`cogpose.detect.mask_query`; then
        ``extra["detection"]``). Raises :class:`~cogpose.errors.InputError` for invalid views (empty mask, too few
        depth points...), :class:`cogpose.detect.ObjectNotFound` when a query without a mask lacks the object."""
        from cogpose.detect import mask_query

        t0 = time.perf_counter()
        query = mask_query(self, query, reference)
        result = self._run([self.prepare(query, reference)], time.perf_counter() - t0, [(query, reference)])[0]
        if getattr(query, "detection", None) is not None:
            result.extra["detection"] = query.detection.summary()
        return result

    def estimate_batch(self, pairs: Iterable[tuple[Any, Any]], batch_size: int = 8) -> list[PoseResult]:
        """:meth:`estimate` for many ``(query, reference)`` pairs, ``batch_size`` pairs per network call.

        Results equal the unbatched ones up to floating point; timings are per pair (batch time / size).
        """
        if batch_size < 1:
            raise InputError(f"batch_size: must be >= 1, got {batch_size}")
        pairs = list(pairs)
        results: list[PoseResult] = []
        for s in range(0, len(pairs), batch_size):
            chunk = pairs[s : s + batch_size]
            t0 = time.perf_counter()
            samples = []
            for i, pair in enumerate(chunk):
                if not isinstance(pair, (tuple, list)) or len(pair) != 2:
                    raise InputError(f"pairs[{s + i}]: expected a (query, reference) tuple")
                samples.append(self.prepare(pair[0], pair[1]))
            results.extend(self._run(samples, time.perf_counter() - t0, [tuple(p) for p in chunk]))
        return results

    def refine(self, query: Any, reference: Any, T_init: Any) -> PoseResult:
        """:meth:`estimate` starting from a known pose ``T_init`` (``[4, 4]`` reference camera -> query camera,
        mm), e.g. the previous frame's pose when tracking (:mod:`cogpose.track`).

        The coarse phase is skipped and the network's fine phase (``refine_iters`` passes, at least one) starts from
        ``T_init``; with the full pipeline :meth:`PostProcessor.from_pose` then verifies the fine phase's pose
        (``"network"``) and ``T_init`` (``"init"``) and polishes both (``extra["hypothesis"]``, ``+icp`` when
        polished). ``score`` is the same verification score as :meth:`estimate`'s. ``extra["start"]`` is ``"init"``.
        """
        T = np.asarray(T_init, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_init: expected a finite 4x4 matrix, got shape {T.shape}")
        T_rq = np.linalg.inv(T)  # the network's direction: query -> reference
        init = (torch.from_numpy(T_rq[None, :3, :3].copy()), torch.from_numpy(T_rq[None, :3, 3].copy()))
        t0 = time.perf_counter()
        sample = self.prepare(query, reference)
        return self._run([sample], time.perf_counter() - t0, [(query, reference)], init=init)[0]

    def estimate_multi(self, query: Any, references: Sequence[Any], **kwargs: Any):
        """Object pose in the query camera from several references, each with ``pose = T_r_model``: the best by
        score wins, optionally fused with the ones that agree -> :class:`cogpose.multiref.MultiPoseResult`
        (keyword options: :func:`cogpose.multiref.estimate_multi`)."""
        from cogpose.multiref import estimate_multi

        return estimate_multi(self, query, references, **kwargs)

    def track(self, frames: Iterable[Any], reference: Any, **kwargs: Any):
        """Poses of a sequence of query views against one reference (:func:`cogpose.track.track_sequence`)."""
        from cogpose.track import track_sequence

        return track_sequence(self, frames, reference, **kwargs)

    def __repr__(self) -> str:
        return (f"PoseEstimator(backbone={self.backbone_name}, device={self.device}, checkpoint={self.checkpoint}, "
                f"points={self.n_fine}/{self.n_coarse})")  # fmt: skip
