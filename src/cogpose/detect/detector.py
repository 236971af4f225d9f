"""``Detector``: find the object of ONE reference RGB-D view in a query RGB-D scene.

::

    from cogpose.detect import Detector
    det = Detector()                                    # default_conf; Detector({"top_k": 3}) overrides
    dets = det.detect(scene_view, reference_view)       # list[ScoredDetection], best first
    mask = dets[0].mask(scene_view.shape)               # bool [H, W]
    det.found(dets)                                     # best score >= conf["threshold"]

Stages:

1. class-agnostic proposals from the scene's depth and colour (:func:`cogpose.detect.proposals.propose`);
2. cheap cues for every proposal against the reference (:mod:`cogpose.detect.scoring`): colour histogram and
   metric size, combined by a weighted geometric mean;
3. the ``rerank`` best by the cheap score also get the appearance cue: the backbone's descriptors
   (``xfeat_mnv2``) on a crop around the proposal against those of the reference crop, and the final score
   combines all three;
4. the ``top_k`` best are brought to full resolution and returned as BOP detections (COCO RLE, ``[x, y, w, h]``
   box, score, time for the whole image).

The reference view must have its object mask; the scene view needs depth (its mask is ignored).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from cogpose.data.detections import Detection, encode_mask
from cogpose.detect import scoring as S
from cogpose.detect.proposals import (Proposal, ProposalConf, ProposalSet, full_resolution_mask, propose,
                                      refine_by_colour, rgb_to_lab)
from cogpose.errors import InputError, require

__all__ = ["Detector", "ScoredDetection", "ObjectNotFound", "default_conf", "check_scene", "check_reference"]


class ObjectNotFound(InputError):
    """The best proposal scores below the detector's threshold: the reference object is not in the scene."""


#: The detector's configuration (plain dict: YAML-loadable, overridable key by key).
#:
#: ``threshold`` ("not found" below it) was calibrated on rendered scenes only (``benchmarks/bench_detect.py
#: --calibrate``: procedural objects on a table, the target present in half of them, absent in the others; the
#: threshold is the midpoint between the 95th percentile of the best score when absent and the 5th percentile of
#: the true detection's score when present). The cue weights, ``size_sigma`` and ``desc_chance`` were chosen by
#: reasoning and on rendered scenes (a look-alike of another size must lose), ``rerank`` 4 and ``refine`` 3 after
#: seeing ycbv_real results (the per-cue scores of its true detections: size >= 0.55, colour >= 0.69).
default_conf: dict[str, Any] = {
    "top_k": 3,  # detections returned
    "rerank": 4,  # proposals that get the backbone descriptor cue
    "weights": {"colour": 1.0, "size": 1.0, "descriptor": 1.0},
    "size_sigma": 0.35,  # log-ratio tolerance of the extents (0.35: about x1.4 at one sigma)
    "descriptors": True,  # False: colour + size only (no backbone)
    "backbone": "xfeat_mnv2",
    "crop_size": 160,  # backbone crop (px) of the reference and of each reranked proposal
    "desc_points": 192,  # pixels sampled per region for the descriptor cue
    "desc_chance": 0.4,  # descriptor similarity of unrelated regions, mapped to 0 (same object: 0.7-0.95)
    "refine": 3,  # best proposals re-cut with the reference's colours (proposals.refine_by_colour); 0: off
    "refine_bins": (5, 12, 12),  # L*, a*, b* bins of that colour model
    "threshold": 0.63,  # calibrated on rendered scenes (above; 16 scenes: absent p95 0.590, present p5 0.677)
    "proposals": {},  # overrides of ProposalConf
    "seed": 0,
}


@dataclass
class ScoredDetection(Detection):
    """A :class:`~cogpose.data.detections.Detection` with how it was found: ``kind`` of proposal and the
    per-cue scores ``cues`` (``colour``, ``size``, ``descriptor`` when computed)."""

    kind: str = ""
    cues: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready ``score, bbox [x, y, w, h], pixels, kind, cues, time``."""
        m = self._mask
        return {"score": float(self.score), "bbox": [float(v) for v in self.bbox], "kind": self.kind,
                "pixels": int(m.sum()) if m is not None else None,
                "cues": {k: float(v) for k, v in self.cues.items()}, "time": float(self.time)}


def _merge(base: Mapping[str, Any], over: Mapping[str, Any] | None, name: str = "conf") -> dict[str, Any]:
    out = dict(base)
    for k, v in (over or {}).items():
        if k not in base:
            raise InputError(f"{name}: unknown key {k!r} (known: {', '.join(sorted(base))})")
        out[k] = _merge(base[k], v, f"{name}.{k}") if isinstance(base[k], dict) and base[k] and isinstance(v, Mapping) else v
    return out


def check_scene(view: Any, name: str = "scene") -> None:
    """Raise :class:`InputError` naming the scene when it cannot be searched (no colour image, no depth)."""
    src = getattr(view, "sources", {}) or {}
    label = src.get("depth", name)
    depth = np.asarray(getattr(view, "depth", None))
    if depth.ndim != 2 or depth.dtype.kind not in "fiu":
        raise InputError(f"{label}: the scene needs a [H, W] depth map in mm, got {depth.dtype} {tuple(depth.shape)}")
    n = int(np.count_nonzero(np.isfinite(depth) & (depth > 0)))
    if n < 0.01 * depth.size:
        raise InputError(f"{label}: the scene has no usable depth ({n} of {depth.size} pixels have a measurement); "
                         "detection needs depth")
    from cogpose.data.views import check_intrinsics

    check_intrinsics(getattr(view, "K", None), src.get("K", f"{name}: K"))
    rgb = np.asarray(getattr(view, "rgb", None))
    if rgb.ndim != 3 or rgb.shape[:2] != depth.shape:
        raise InputError(f"{src.get('rgb', name)}: the scene's colour image must be [H, W, 3] of the depth's size "
                         f"{depth.shape[1]}x{depth.shape[0]}, got {tuple(rgb.shape)}")


def check_reference(view: Any, name: str = "reference") -> None:
    """Raise :class:`InputError` naming the reference when its mask is missing, empty or without depth."""
    src = getattr(view, "sources", {}) or {}
    mask = getattr(view, "mask", None)
    label = src.get("mask", name)
    if mask is None or np.asarray(mask).ndim != 2 or not np.asarray(mask).any():
        raise InputError(f"{label}: the reference needs its object mask (mask.png, or a box / point prompt); "
                         "it is missing or empty")
    n = int(np.count_nonzero(np.asarray(mask, bool) & (np.asarray(view.depth) > 0)))
    if n < 32:
        raise InputError(f"{label}: only {n} reference mask pixels have depth (at least 32 needed for its size)")


class Detector:
    """Find the object of a reference view in a scene (module docstring).

    Args:
        conf: overrides of :data:`default_conf` (nested dicts merged key by key; unknown keys are an error).
        backbone: a built feature backbone to use for the descriptor cue (default: built on first use).
    """

    default_conf = default_conf

    def __init__(self, conf: Mapping[str, Any] | None = None, backbone: Any = None) -> None:
        self.conf = _merge(default_conf, conf)
        self.proposal_conf = dataclasses.replace(ProposalConf(), **self.conf["proposals"])
        self._backbone = backbone
        for module in ("scipy.ndimage", "scipy.sparse.csgraph", "pycocotools.mask"):  # fail early, time no import
            require(module, "data")

    # -------------------------------------------------------------- backbone
    @property
    def backbone(self):
        if self._backbone is None:
            from cogpose.features import build_backbone

            self._backbone = build_backbone(self.conf["backbone"])
        return self._backbone

    def _descriptors(self, rgb: np.ndarray, masks: list[np.ndarray], uvs: list[np.ndarray]):
        """Unit descriptors ``[B, N, d]`` (torch) of ``uvs[b] [N, 2]`` pixels in square crops around ``masks[b]``."""
        import torch

        from cogpose.data.sampling import crop_around_mask

        crops, uvc = [], []
        for m, uv in zip(masks, uvs):
            c, u = crop_around_mask(rgb, m, uv, size=int(self.conf["crop_size"]))
            crops.append(c)
            uvc.append(u)
        with torch.inference_mode():
            f = self.backbone(torch.from_numpy(np.stack(crops)), torch.from_numpy(np.stack(uvc)))
        return torch.nn.functional.normalize(f.float(), dim=-1)

    def _sample_uv(self, mask: np.ndarray, n: int, stride: int, rng: np.random.Generator) -> np.ndarray:
        ys, xs = np.nonzero(mask)
        idx = rng.choice(len(ys), size=n, replace=len(ys) < n)
        return np.stack([xs[idx], ys[idx]], -1).astype(np.float64) * stride

    # -------------------------------------------------------------- reference
    def reference_stats(self, reference: Any) -> dict[str, Any]:
        """What proposals are compared with: shape and colour statistics of the reference mask."""
        check_reference(reference)
        from cogpose.data.segment import _backproject

        depth = np.asarray(reference.depth, np.float64)
        m = np.asarray(reference.mask, bool)
        pts = _backproject(depth, np.asarray(reference.K, np.float64), 0, 0)[m & (depth > 0)]
        return {"shape": S.shape_stats(pts),
                "colour": S.colour_stats(rgb_to_lab(np.asarray(reference.rgb)[m]))}

    # -------------------------------------------------------------- detect
    def score_proposals(self, props: ProposalSet, scene_rgb: np.ndarray, reference: Any) -> list[dict[str, Any]]:
        """Score every proposal against the reference -> one dict per proposal (``index``, ``kind``, ``cues``,
        ``score``), best first."""
        c = self.conf
        ref = self.reference_stats(reference)
        w = c["weights"]
        rows = []
        for i, p in enumerate(props.proposals):
            cues = {"colour": S.colour_similarity(S.colour_stats(props.lab[p.mask]), ref["colour"]),
                    "size": S.size_similarity(S.shape_stats(props.points[p.mask]), ref["shape"],
                                              sigma=c["size_sigma"])}
            rows.append({"index": i, "kind": p.kind, "cues": cues, "score": S.combine(cues, w)})
        rows.sort(key=lambda r: -r["score"])
        n_re = min(int(c["rerank"]), len(rows)) if c["descriptors"] and w.get("descriptor", 0) > 0 else 0
        if n_re > 0:
            rng = np.random.default_rng(c["seed"])
            n = int(c["desc_points"])
            rmask = np.asarray(reference.mask, bool) & (np.asarray(reference.depth) > 0)
            f_ref = self._descriptors(np.asarray(reference.rgb), [rmask], [self._sample_uv(rmask, n, 1, rng)])[0]
            s = props.stride
            masks, uvs = [], []
            for r in rows[:n_re]:
                pm = props.proposals[r["index"]].mask
                up = np.zeros(props.shape, bool)
                ys, xs = np.nonzero(pm)
                up[ys * s, xs * s] = True
                masks.append(up)
                uvs.append(self._sample_uv(pm, n, s, rng))
            f_q = self._descriptors(np.asarray(scene_rgb), masks, uvs)
            raw = (f_q @ f_ref.T).amax(-1).mean(-1)  # [B] mean best cosine of the proposal's pixels
            lo = float(c["desc_chance"])
            sims = ((raw - lo) / (1.0 - lo)).clamp(0, 1).tolist()
            for r, sim in zip(rows[:n_re], sims):
                r["cues"]["descriptor"] = float(sim)
                r["score"] = S.combine(r["cues"], w)
            head = sorted(rows[:n_re], key=lambda r: -r["score"])
            # proposals without the descriptor cue rank below the reranked ones
            rows = head + rows[n_re:]
        n_ref = min(int(c["refine"]), len(rows))
        if n_ref > 0:
            rows = self._refine(props, reference, ref, rows, n_ref)
        return rows

    def _refine(self, props: ProposalSet, reference: Any, ref: dict, rows: list[dict], n: int) -> list[dict]:
        """Add the colour re-cut (:func:`refine_by_colour`) of the ``n`` best rows, scored with their own colour
        and size and their parent's descriptor cue; best first again."""
        c = self.conf
        bins = tuple(int(b) for b in c["refine_bins"])
        m = np.asarray(reference.mask, bool)
        hist = S.colour_stats(rgb_to_lab(np.asarray(reference.rgb)[m]), bins)
        min_px = max(4, int(round(self.proposal_conf.min_pixels / props.stride**2)))
        new = []
        for r in rows[:n]:
            parent = props.proposals[r["index"]].mask
            cut = refine_by_colour(props, parent, hist, bins)
            if cut is None or cut.sum() < min_px or np.array_equal(cut, parent):
                continue
            cues = dict(r["cues"])
            cues["colour"] = S.colour_similarity(S.colour_stats(props.lab[cut]), ref["colour"])
            cues["size"] = S.size_similarity(S.shape_stats(props.points[cut & props.off_plane]), ref["shape"],
                                             sigma=c["size_sigma"])
            props.proposals.append(Proposal(cut, "refined", (r["index"],)))
            new.append({"index": len(props.proposals) - 1, "kind": "refined", "cues": cues,
                        "score": S.combine(cues, c["weights"])})
        if not new:
            return rows
        head = sorted(rows[:n] + new, key=lambda r: -r["score"])
        return head + rows[n:]

    def detect(self, scene_view: Any, reference_view: Any, top_k: int | None = None) -> list[ScoredDetection]:
        """The ``top_k`` (default ``conf["top_k"]``) best proposals as detections, best first.

        Args:
            scene_view: the query scene (``rgb``, ``depth``, ``K``; any mask is ignored).
            reference_view: the reference (``rgb``, ``depth``, ``K``, ``mask``).
            top_k: number of detections (>= 1).

        Raises:
            InputError: a scene without depth, a reference without a mask (:func:`check_scene`,
                :func:`check_reference`), ``top_k < 1``.
        """
        if self.conf["descriptors"]:
            self.backbone  # built (weights loaded) once, outside the per-image time
        t0 = time.perf_counter()
        k = int(self.conf["top_k"] if top_k is None else top_k)
        if k < 1:
            raise InputError(f"top_k: must be >= 1, got {k}")
        check_scene(scene_view)
        check_reference(reference_view)
        depth = np.asarray(scene_view.depth, np.float64)
        props = propose(np.asarray(scene_view.rgb), depth, np.asarray(scene_view.K, np.float64), self.proposal_conf)
        rows = self.score_proposals(props, scene_view.rgb, reference_view) if len(props) else []
        out = []
        obj = getattr(reference_view, "obj_id", None)
        for r in rows[:k]:
            m = full_resolution_mask(props.proposals[r["index"]].mask, depth, props.stride, self.proposal_conf.segment)
            ys, xs = np.nonzero(m)
            bbox = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.float64)
            d = ScoredDetection(scene_id=int(getattr(scene_view, "scene_id", None) or 0),
                                im_id=int(getattr(scene_view, "im_id", None) or 0), obj_id=int(obj or 0),
                                score=float(r["score"]), bbox=bbox, segmentation=encode_mask(m), index=len(out),
                                kind=r["kind"], cues={kk: float(v) for kk, v in r["cues"].items()})
            d._mask = m
            out.append(d)
        dt = time.perf_counter() - t0
        for d in out:
            d.time = dt
        return out

    def found(self, detections: list[Detection]) -> bool:
        """Whether the best detection reaches ``conf["threshold"]``."""
        return bool(detections) and float(detections[0].score) >= float(self.conf["threshold"])

    def best_mask(self, scene_view: Any, reference_view: Any, name: str = "query") -> tuple[np.ndarray, ScoredDetection]:
        """The best detection's mask ``bool [H, W]`` and the detection; :class:`ObjectNotFound` (naming the
        reference and ``name``) when its score is under the threshold."""
        dets = self.detect(scene_view, reference_view, top_k=1)
        if not self.found(dets):
            best = f"{dets[0].score:.3f}" if dets else "none (no proposal)"
            ref = getattr(reference_view, "name", "") or "reference"
            raise ObjectNotFound(f"{name}: the reference object {ref!r} was not found in the scene (best score {best}, "
                                 f"threshold {self.conf['threshold']:.3f})")
        return dets[0]._mask, dets[0]
