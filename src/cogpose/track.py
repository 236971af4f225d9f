"""Pose tracking over a sequence of query views against one reference.

:func:`track_sequence` estimates the first frame from scratch (:meth:`PoseEstimator.estimate`: coarse and fine
phases, RANSAC hypotheses, verification, ICP polish) and every later frame from the previous frame's pose
(:meth:`PoseEstimator.refine`: backbone, the fine phase starting from the previous pose, verification of the
fine-phase pose against the previous pose itself, ICP polish from both; no coarse phase, no RANSAC). When a
tracked frame's score falls below ``reinit_score`` the frame is estimated again from scratch and the better
scored of the two results is kept (``mode = "reinit"``); the next frame starts from the kept pose.

Frames come from :func:`frames_from_folder` (a folder of view folders, sorted by name) or
:func:`frames_from_bop_scene` (one object in one BOP scene), both lazy (one frame in memory at a time). Outputs:
:func:`write_jsonl` (one JSON line per frame), :func:`cogpose.eval.results_io.to_bop_estimates` +
:func:`~cogpose.eval.results_io.write_results` (BOP19 CSV) and :func:`write_gif` (pose overlays, :func:`cogpose.vis.overlay.draw_pose_overlay`).

The pose convention is :mod:`cogpose.geometry.transforms`': ``T_query_reference`` maps the reference camera to
the frame's camera; with the reference's object pose ``T_r_model`` the object pose in the frame's camera is
``T_query_model = T_query_reference @ T_r_model``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from cogpose.errors import InputError

__all__ = [
    "FrameEstimate",
    "TrackResult",
    "track_sequence",
    "frames_from_folder",
    "frames_from_bop_scene",
    "write_jsonl",
    "write_gif",
    "DEFAULT_REINIT_SCORE",
]

#: a tracked frame scoring below this is estimated again from scratch: catches a lost track (a view of the far
#: side or of another object scores < 0.06), not every wrong pose (docs/USAGE.md, section 9)
DEFAULT_REINIT_SCORE = 0.2


@dataclass
class FrameEstimate:
    """The pose of one frame.

    Attributes:
        index: position in the sequence; name, scene_id, im_id, obj_id: the frame view's identifiers.
        mode: ``"init"`` (first frame, from scratch), ``"track"`` (from the previous pose) or ``"reinit"`` (tracked
            score below the threshold, estimated again from scratch).
        score: score of the kept result; tracked_score: score of the tracked result (``None`` for ``init``).
        reinit_won: with ``mode="reinit"``: the from-scratch result was kept (its score was higher).
        T_query_reference: ``[4, 4]`` reference camera -> frame camera (mm).
        T_query_model: ``[4, 4]`` object pose in the frame camera, ``None`` without a reference pose.
        time_s: seconds spent on this frame (estimates only, not loading).
        rotation_error_deg, translation_error_mm: error of the object pose when the frame has a GT pose.
        hypothesis: the hypothesis the kept pose came from (``PoseResult.extra["hypothesis"]``).
        result: the kept :class:`~cogpose.estimator.PoseResult` (not serialised): always set while ``on_frame``
            runs, kept afterwards only with ``track_sequence(keep_results=True)`` (each holds its clouds and
            confidences, ~0.5 MB: a long sequence would grow without bound).
    """

    index: int
    name: str
    mode: str
    score: float
    T_query_reference: np.ndarray
    T_query_model: np.ndarray | None
    time_s: float
    tracked_score: float | None = None
    reinit_won: bool | None = None
    scene_id: int | None = None
    im_id: int | None = None
    obj_id: int | None = None
    rotation_error_deg: float | None = None
    translation_error_mm: float | None = None
    hypothesis: str | None = None
    result: Any = field(default=None, repr=False)

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in ("index", "name", "scene_id", "im_id", "obj_id", "mode", "score",
                                           "tracked_score", "reinit_won", "time_s")}
        d["hypothesis"] = self.hypothesis
        d["T_query_reference"] = self.T_query_reference.tolist()
        d["T_query_model"] = None if self.T_query_model is None else self.T_query_model.tolist()
        if self.rotation_error_deg is not None:
            d["rotation_error_deg"], d["translation_error_mm"] = self.rotation_error_deg, self.translation_error_mm
        return d


@dataclass
class TrackResult:
    """All frames plus the run's summary (``fps`` = frames / seconds spent estimating)."""

    frames: list[FrameEstimate]
    reinit_score: float
    total_s: float

    @property
    def fps(self) -> float:
        return len(self.frames) / self.total_s if self.total_s > 0 else 0.0

    @property
    def n_reinit(self) -> int:
        return sum(f.mode == "reinit" for f in self.frames)

    def summary(self) -> dict:
        s: dict[str, Any] = {
            "frames": len(self.frames), "fps": self.fps, "total_s": self.total_s,
            "seconds_per_frame": self.total_s / len(self.frames) if self.frames else None,
            "reinit_score": self.reinit_score, "n_reinit": self.n_reinit,
            "n_reinit_won": sum(bool(f.reinit_won) for f in self.frames),
            "mean_score": float(np.mean([f.score for f in self.frames])) if self.frames else None,
            "min_score": float(min(f.score for f in self.frames)) if self.frames else None,
        }  # fmt: skip
        # the first frame and re-initialised ones run the whole pipeline, tracked ones only the fine phase + polish
        s["seconds_per_frame_by_mode"] = {
            m: float(np.mean([f.time_s for f in self.frames if f.mode == m]))
            for m in ("init", "track", "reinit") if any(f.mode == m for f in self.frames)
        }
        errs = [f for f in self.frames if f.rotation_error_deg is not None]
        if errs:
            s["max_rotation_error_deg"] = max(f.rotation_error_deg for f in errs)
            s["max_translation_error_mm"] = max(f.translation_error_mm for f in errs)
            s["median_rotation_error_deg"] = float(np.median([f.rotation_error_deg for f in errs]))
            s["median_translation_error_mm"] = float(np.median([f.translation_error_mm for f in errs]))
        return s


def _progress(total: int | None, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is in the data extra; no bar without it
        return None
    return tqdm(total=total, desc="track", unit="frame", dynamic_ncols=True)


def track_sequence(
    estimator: Any,
    frames: Iterable[Any],
    reference: Any,
    reinit_score: float = DEFAULT_REINIT_SCORE,
    progress: bool = False,
    on_frame: Callable[[Any, FrameEstimate], None] | None = None,
    keep_results: bool = False,
) -> TrackResult:
    """Track the object of ``reference`` through ``frames`` (module docstring).

    Args:
        estimator: a :class:`~cogpose.estimator.PoseEstimator`.
        frames: query :class:`~cogpose.data.views.RGBDView` s in order (any iterable; read one at a time).
        reference: the reference view; with ``reference.pose`` (``T_r_model``) the object poses are reported.
        reinit_score: a tracked frame scoring below this is estimated again from scratch (``1.0``: every frame;
            ``0``: never).
        progress: show a tqdm progress bar (when tqdm is installed).
        on_frame: called as ``on_frame(view, frame_estimate)`` after each frame (e.g. to draw an overlay while
            the view is in memory); ``frame_estimate.result`` is the frame's full PoseResult there.
        keep_results: keep every frame's PoseResult in the returned frames (memory grows with the sequence:
            ~0.5 MB a frame); by default only the poses, scores and errors are kept.

    Returns:
        :class:`TrackResult`.
    """
    from cogpose.geometry.transforms import pose_errors

    T_r_m = None if getattr(reference, "pose", None) is None else np.asarray(reference.pose, dtype=np.float64)
    total = len(frames) if hasattr(frames, "__len__") else None
    bar = _progress(total, progress)
    out: list[FrameEstimate] = []
    prev = None
    t_all = 0.0
    try:
        for i, view in enumerate(frames):
            t0 = time.perf_counter()
            tracked_score = reinit_won = None
            if prev is None:
                res, mode = estimator.estimate(view, reference), "init"
            else:
                res, mode = estimator.refine(view, reference, prev), "track"
                tracked_score = float(res.score)
                if res.score < reinit_score:
                    fresh = estimator.estimate(view, reference)
                    mode, reinit_won = "reinit", bool(fresh.score > res.score)
                    if reinit_won:
                        res = fresh
            dt = time.perf_counter() - t0
            t_all += dt
            T_q_r = np.asarray(res.T, dtype=np.float64)
            prev = T_q_r
            fe = FrameEstimate(index=i, name=getattr(view, "name", "") or f"frame {i}", mode=mode, score=float(res.score),
                               T_query_reference=T_q_r, T_query_model=None if T_r_m is None else T_q_r @ T_r_m,
                               time_s=dt, tracked_score=tracked_score, reinit_won=reinit_won,
                               scene_id=getattr(view, "scene_id", None), im_id=getattr(view, "im_id", None),
                               obj_id=getattr(view, "obj_id", None),
                               hypothesis=(getattr(res, "extra", None) or {}).get("hypothesis"), result=res)
            if fe.T_query_model is not None and getattr(view, "pose", None) is not None:
                fe.rotation_error_deg, fe.translation_error_mm = map(float, pose_errors(fe.T_query_model, view.pose))
            out.append(fe)
            if on_frame is not None:
                on_frame(view, fe)
            if not keep_results:
                fe.result = None
            if bar is not None:
                bar.set_postfix(score=f"{fe.score:.2f}", mode=mode, refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return TrackResult(frames=out, reinit_score=float(reinit_score), total_s=t_all)


# ------------------------------------------------------------------------------------------------ inputs
class _LazyFrames:
    """A sized, re-iterable sequence of frames loaded on access (``len`` drives the progress bar)."""

    def __init__(self, items: list, load: Callable[[Any], Any]):
        self._items, self._load = items, load

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Any]:
        for it in self._items:
            yield self._load(it)


def frames_from_folder(folder: str | Path) -> _LazyFrames:
    """The view folders inside ``folder`` (every sub-folder holding a ``camera.json``), sorted by name, each
    loaded with :meth:`RGBDView.from_folder` when reached. Frames without ``view.json`` ids get ``im_id`` = their
    position."""
    from cogpose.data.views import RGBDView

    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root}: frames folder not found")
    subs = sorted(p for p in root.iterdir() if p.is_dir() and (p / "camera.json").is_file())
    if not subs:
        raise InputError(f"{root}: no view folders (sub-folders with rgb.png, depth.png, mask.png, camera.json) found")

    def load(item: tuple[int, Path]):
        i, path = item
        v = RGBDView.from_folder(path)
        if v.im_id is None:
            v.im_id = i
        return v

    return _LazyFrames(list(enumerate(subs)), load)


def frames_from_bop_scene(scene_dir: str | Path, obj_id: int, mask: str = "visib", instance: int = 0,
                          split_root: str | Path | None = None) -> tuple[_LazyFrames, list[int]]:
    """Frames of object ``obj_id`` in one BOP scene folder (``.../SPLIT/SCENEID``): every image holding the
    object, in image-id order, as GT instance views (:meth:`BopDataset.view`, GT mask ``mask_visib`` by default).

    ``instance``: which instance of the object when an image holds several (0 = the first in ``scene_gt.json``).
    Returns ``(frames, skipped)``: the images without the object are skipped and listed.
    """
    from cogpose.data.bop import BopDataset

    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise InputError(f"{scene_dir}: BOP scene folder not found")
    if not scene_dir.name.isdigit() or not (scene_dir / "scene_gt.json").is_file():
        raise InputError(f"{scene_dir}: not a BOP scene folder (SPLIT/SCENEID/ with scene_gt.json)")
    ds = BopDataset(split_root or scene_dir.parent)
    sid = int(scene_dir.name)
    items, skipped = [], []
    for im in ds.image_ids(sid):
        inst = [g for g in ds.instances_in_image(sid, im) if g.obj_id == int(obj_id)]
        if len(inst) > instance:
            items.append((im, inst[instance].gt_id))
        else:
            skipped.append(im)
    if not items:
        raise InputError(f"{scene_dir}: object {obj_id} is in none of the {len(skipped)} images of scene_gt.json")
    return _LazyFrames(items, lambda it: ds.view(sid, it[0], it[1], mask=mask)), skipped


# ------------------------------------------------------------------------------------------------ outputs
def write_jsonl(result: TrackResult, path: str | Path) -> Path:
    """One JSON object per frame (:meth:`FrameEstimate.to_json`), written atomically."""
    from cogpose.io import atomic_write_bytes

    text = "".join(json.dumps(f.to_json()) + "\n" for f in result.frames)
    path = Path(path)
    atomic_write_bytes(text.encode("utf-8"), path)
    return path


def overlay_frame(view: Any, fe: FrameEstimate, reference: Any = None, width: int | None = None) -> np.ndarray:
    """The pose overlay of one frame (estimate blue, GT white when known) with a caption, ``uint8 [H, W, 3]``;
    ``width`` scales it down (keeps the aspect)."""
    from PIL import Image, ImageDraw

    from cogpose.vis.overlay import draw_pose_overlay

    T_gt = None
    if reference is not None and getattr(reference, "pose", None) is not None and getattr(view, "pose", None) is not None:
        T_gt = np.asarray(view.pose) @ np.linalg.inv(np.asarray(reference.pose))
    img = draw_pose_overlay(view.rgb, view.K, fe.result.points_reference, fe.T_query_reference, T_gt)
    im = Image.fromarray(img)
    if width is not None and im.width > width:
        im = im.resize((int(width), max(1, round(im.height * width / im.width))), Image.BILINEAR)
    caption = f"{fe.index} {fe.mode} score {fe.score:.2f}"
    if fe.rotation_error_deg is not None:
        caption += f"  err {fe.rotation_error_deg:.1f} deg {fe.translation_error_mm:.0f} mm"
    ImageDraw.Draw(im).text((4, 3), caption, fill=(255, 255, 0))
    return np.asarray(im)


def write_gif(images: list[np.ndarray], path: str | Path, fps: float = 5.0) -> Path:
    """An animated GIF (loops forever) of ``images`` (``uint8 [H, W, 3]``, same size) at ``fps`` frames per second."""
    import io

    from PIL import Image

    from cogpose.io import atomic_write_bytes

    if not images:
        raise InputError("GIF: no frames")
    pics = [Image.fromarray(np.asarray(im, dtype=np.uint8)) for im in images]
    buf = io.BytesIO()
    pics[0].save(buf, format="GIF", save_all=True, append_images=pics[1:], duration=int(round(1000.0 / fps)), loop=0)
    path = Path(path)
    atomic_write_bytes(buf.getvalue(), path)
    return path
