"""Label-free wide-baseline targets: verified near pseudo poses composed along a capture.

Pseudo-pose self-training (``train.pseudo_pose``) teaches the pairs whose own pseudo pose is right, and those are
near pairs: on wide frame pairs the estimator's pose is too often wrong to be a target (docs/TRAINING.md). A
capture knows more than its pairs one by one: frames ``a -> b -> c`` of one camera path are linked, and the pose
from ``a`` to ``c`` is the composition of the near poses along the path, right when each link is right, however
far ``a`` and ``c`` are apart. This module builds those targets without reading any pose:

1. **captures**: the views of one object in one scene of a view cache, in frame order (the names
   ``SCENE_IMAGE/INSTANCE`` of :func:`cogpose.data.view_cache.build_view_cache`); a capture is a property of the
   recording (which frames were filmed together), not a pose;
2. **edges**: the estimator's pose (network + hypotheses + verification + polish on the cached points, as the
   trainer's pseudo poses) between frames at most ``max_gap`` apart, kept when it verifies (``min_score``);
3. **averaging**: the frames' poses of a capture that agree best with all its verified edges
   (:func:`average_capture`: robust rotation averaging, then translations by weighted least squares). Each
   frame is reached by several edges (up to ``2 * max_gap``), so independent edge errors average out instead of
   adding up along a chain, and an edge that disagrees with the others (a flip) is weighted down;
4. **confirmation and targets**: a frame is kept when at least ``min_support`` of its edges agree with the
   averaged poses (rotation within ``tol_deg``, translation within ``tol_frac`` of the capture's point extent);
   every ordered pair of kept frames gets the target ``T_q T_r^-1``, however far apart the frames are.

The result (:class:`PoseGraphTargets`, saved as a ``.pt`` dict) feeds
:class:`cogpose.data.view_cache.CachedPairDataset` (``targets``): pairs are drawn by the bins of their *target*
rotation (the pseudo pose's own angle, no GT) and carry the target as ``T_q_r``. GT is read only by
:func:`target_errors` (monitoring, never by the build). ``python -m cogpose.train.pose_graph --help``.

Pose convention (``cogpose.geometry.transforms``): ``T_b_a`` maps points of view ``a``'s camera frame into view
``b``'s, ``x_b = R x_a + t`` (mm); an edge ``(a, b)`` stores ``T_b_a`` (query ``b``, reference ``a``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from cogpose.data.pose_targets import PoseGraphTargets
from cogpose.errors import InputError
from cogpose.geometry.transforms import invert, rotation_angle_deg
from cogpose.io import open_append

__all__ = ["PoseGraphConfig", "PoseGraphTargets", "captures", "near_pairs", "average_capture", "compose_captures",
           "estimate_edges", "frames_per_capture_of", "build_pose_graph", "target_errors"]


@dataclass
class PoseGraphConfig:
    """Settings of :func:`build_pose_graph` (defaults: ``configs/train_cpu_unsup_graph.yaml``'s build)."""

    max_gap: int = 3  # edges between frames at most this many places apart in a capture
    min_score: float = 0.4  # an edge's verification score (the trainer's pseudo_pose.min_score)
    tol_deg: float = 5.0  # an edge agrees with the averaged poses: rotation residual (also the Cauchy scale)
    tol_frac: float = 0.05  # ... and translation residual / the capture's point extent
    min_support: int = 3  # a frame is confirmed by at least this many agreeing edges
    min_frames: int = 3  # captures with fewer frames are left out
    frames_per_capture: int = 0  # images per recording (captures(); 0: the cache's synth_config.json views_per_scene)
    n_fine: int = 1024  # points per view for the edge estimates (the default pipeline's)
    n_coarse: int = 256
    n_hypotheses: int = 128  # the trainer's pseudo-pose estimator
    batch_size: int = 8
    seed: int = 0


def captures(names: Sequence[str], obj_id: Sequence[int] | np.ndarray, min_frames: int = 3,
             frames_per_capture: int = 0) -> list[np.ndarray]:
    """View indices of each capture (one object in one recording), in frame order.

    Args:
        names: ``[V]`` view names ``PREFIX_IMAGE/INSTANCE`` (a view cache's ``name``: shard and image index).
        obj_id: ``[V]`` object id per view.
        min_frames: captures with fewer views are left out.
        frames_per_capture: > 0: image ``i`` belongs to recording ``i // frames_per_capture`` (``cogpose synth
            --views-per-scene``: a shard holds several recordings); 0: one recording per prefix.
    """
    obj = np.asarray(obj_id)
    if len(names) != len(obj):
        raise InputError(f"captures: {len(names)} names for {len(obj)} object ids")
    if frames_per_capture < 0:
        raise InputError(f"frames_per_capture: expected >= 0, got {frames_per_capture}")
    groups: dict[tuple[str, int, int], list[tuple[int, int]]] = {}
    for i, n in enumerate(names):
        head = str(n).split("/")[0]
        prefix, sep, image = head.rpartition("_")
        if not sep or not image.isdigit():
            raise InputError(f"captures: view name {n!r} is not PREFIX_IMAGE/INSTANCE")
        rec = int(image) // frames_per_capture if frames_per_capture > 0 else 0
        groups.setdefault((prefix, rec, int(obj[i])), []).append((int(image), i))
    return [np.array([i for _, i in sorted(v)]) for _, v in sorted(groups.items()) if len(v) >= min_frames]


def near_pairs(groups: Sequence[np.ndarray], max_gap: int) -> np.ndarray:
    """``[E, 2]`` edges ``(a, b)``: views of one capture at most ``max_gap`` places apart, ``a`` before ``b``."""
    if max_gap < 1:
        raise InputError(f"max_gap: expected >= 1, got {max_gap}")
    e = [(int(g[i]), int(g[j])) for g in groups for i in range(len(g)) for j in range(i + 1, min(i + max_gap + 1, len(g)))]
    return np.array(e, dtype=np.int64).reshape(-1, 2)


def _proj_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt


def average_capture(n: int, edges: np.ndarray, T: np.ndarray, weight: np.ndarray, scale: float = 1.0,
                    tau_deg: float = 5.0, tau_frac: float = 0.05, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Robust pose averaging of one capture: absolute poses ``T_i`` (``T_0`` ... up to one common motion) that
    agree with the relative edges ``T_b_a ~ T_b T_a^-1``.

    Every edge is a measurement, so the frames' poses are fixed by all the edges that reach them (each frame of a
    capture with ``max_gap`` 3 by up to six), not by one chain: independent edge errors average out instead of
    adding up along a path, and an edge that disagrees with the others (a flip) is weighted down. Rotations:
    iteratively re-weighted chordal averaging (Cauchy weights on the rotation residual, scale ``tau_deg``) from a
    maximum-weight spanning tree; translations: weighted linear least squares with those rotations (Cauchy weights
    on the translation residual, scale ``tau_frac * scale``), a few rounds.

    Args:
        n: frames (local indices ``0 .. n-1``); edges: ``[E, 2]`` local ``(a, b)``; T: ``[E, 4, 4]`` ``T_b_a``;
        weight: ``[E]`` prior weights (> 0: used; e.g. the verification scores); scale: translation scale (mm).
    Returns:
        ``T_abs [n, 4, 4]`` (NaN for frames no used edge reaches from the spanning tree's root), and the
        ``[E, 2]`` rotation (deg) / translation (mm) residuals of every edge under them.
    """
    E = len(edges)
    T_abs = np.full((n, 4, 4), np.nan)
    res = np.full((E, 2), np.inf)
    use = np.nonzero(weight > 0)[0]
    if len(use) == 0:
        return T_abs, res
    # maximum-weight spanning tree (Prim) from the best edge's first frame
    root = int(edges[use[np.argmax(weight[use])], 0])
    adj: dict[int, list[tuple[float, int, np.ndarray]]] = {}
    for k in use:
        a, b = int(edges[k, 0]), int(edges[k, 1])
        adj.setdefault(a, []).append((float(weight[k]), b, T[k]))
        adj.setdefault(b, []).append((float(weight[k]), a, invert(T[k])))
    T_abs[root] = np.eye(4)
    reached = {root}
    while True:
        best = None
        for u in reached:
            for w, v, Tvu in adj.get(u, []):
                if v not in reached and (best is None or w > best[0]):
                    best = (w, v, Tvu @ T_abs[u])
        if best is None:
            break
        T_abs[best[1]] = best[2]
        reached.add(best[1])
    nodes = sorted(reached)
    ue = np.array([k for k in use if int(edges[k, 0]) in reached and int(edges[k, 1]) in reached], dtype=np.int64)
    a, b = edges[ue, 0], edges[ue, 1]
    Rab, tab = T[ue, :3, :3], T[ue, :3, 3]
    w0 = weight[ue]

    def residuals(Ta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pred = Ta[b] @ invert(Ta[a])  # T_b T_a^-1
        rr = rotation_angle_deg(np.swapaxes(pred[:, :3, :3], -1, -2) @ Rab)
        rt = np.linalg.norm(pred[:, :3, 3] - tab, axis=1)
        return rr, rt

    R = T_abs[:, :3, :3].copy()
    for _ in range(iters):  # rotations: R_b ~ R_ba R_a
        rr, _ = residuals(_compose_abs(R, T_abs[:, :3, 3]))
        w = w0 / (1.0 + (rr / tau_deg) ** 2)
        M = np.zeros((n, 3, 3))
        np.add.at(M, b, w[:, None, None] * (Rab @ R[a]))
        np.add.at(M, a, w[:, None, None] * (np.swapaxes(Rab, -1, -2) @ R[b]))
        for i in nodes:
            if i != root:
                R[i] = _proj_so3(M[i])
    rr, _ = residuals(_compose_abs(R, T_abs[:, :3, 3]))
    w_rot = w0 / (1.0 + (rr / tau_deg) ** 2)
    # translations: t_b - R_ba t_a = t_ba, t_root = 0
    col = {v: j for j, v in enumerate(i for i in nodes if i != root)}
    t = np.zeros((n, 3))
    w = w_rot.copy()
    for _ in range(4):
        if not col:
            break
        A = np.zeros((3 * len(ue), 3 * len(col)))
        y = np.zeros(3 * len(ue))
        sw = np.sqrt(w)
        for r_, (ai, bi) in enumerate(zip(a, b)):
            rows = slice(3 * r_, 3 * r_ + 3)
            if int(bi) in col:
                A[rows, 3 * col[int(bi)]: 3 * col[int(bi)] + 3] += sw[r_] * np.eye(3)
            if int(ai) in col:
                A[rows, 3 * col[int(ai)]: 3 * col[int(ai)] + 3] -= sw[r_] * Rab[r_]
            y[rows] = sw[r_] * tab[r_]
        x = np.linalg.lstsq(A, y, rcond=None)[0].reshape(-1, 3)
        for v, j in col.items():
            t[v] = x[j]
        _, rt = residuals(_compose_abs(R, t))
        w = w_rot / (1.0 + (rt / (tau_frac * scale)) ** 2)
    T_abs[nodes] = _compose_abs(R, t)[nodes]
    rr, rt = residuals(T_abs)
    res[ue, 0], res[ue, 1] = rr, rt
    return T_abs, res


def _compose_abs(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.zeros((len(R), 4, 4))
    out[:, :3, :3], out[:, :3, 3], out[:, 3, 3] = R, t, 1.0
    return out


def compose_captures(groups: Sequence[np.ndarray], edges: np.ndarray, T: np.ndarray, ok: np.ndarray,
                     score: np.ndarray | None = None, extent: Mapping[int, float] | None = None,
                     cfg: "PoseGraphConfig | None" = None) -> tuple[PoseGraphTargets, np.ndarray]:
    """Targets for every pair of confirmed frames of a capture: ``T_q T_r^-1`` of :func:`average_capture`.

    A frame is confirmed when at least ``cfg.min_support`` of its verified edges agree with the averaged poses
    (residuals under ``cfg.tol_deg`` and ``cfg.tol_frac`` of the capture's extent): each target then rests on
    frames that several independent estimates place alike.

    Args:
        groups: captures (view indices in frame order); edges ``[E, 2]`` ``(a, b)``, T ``[E, 4, 4]`` ``T_b_a``,
        ok ``[E]`` verified; score ``[E]`` the averaging's prior weights (None: 1); extent: mm per view index.
    Returns:
        the targets (both directions of each pair) and ``[E]`` bool: the edges that agree (inliers).
    """
    cfg = cfg or PoseGraphConfig()
    score = np.ones(len(edges)) if score is None else np.asarray(score, dtype=np.float64)
    where = {int(v): (k, j) for k, g in enumerate(groups) for j, v in enumerate(g)}
    by_group: dict[int, list[int]] = {}
    for e, (a, b) in enumerate(edges):
        ga, gb = where.get(int(a), (-1, 0))[0], where.get(int(b), (-2, 0))[0]
        if ga != gb:
            raise InputError(f"compose_captures: edge ({a}, {b}) joins two captures")
        by_group.setdefault(ga, []).append(e)
    inlier = np.zeros(len(edges), dtype=bool)
    pairs, Ts = [], []
    for k, g in enumerate(groups):
        es = np.array(by_group.get(k, []), dtype=np.int64)
        if len(es) == 0:
            continue
        loc = np.array([[where[int(a)][1], where[int(b)][1]] for a, b in edges[es]])
        w = np.where(ok[es], np.maximum(score[es], 1e-3), 0.0)
        scale = float(extent.get(int(g[0]), 1.0)) if extent is not None else 1.0
        T_abs, res = average_capture(len(g), loc, T[es], w, scale, cfg.tol_deg, cfg.tol_frac)
        good = ok[es] & (res[:, 0] <= cfg.tol_deg) & (res[:, 1] <= cfg.tol_frac * scale)
        inlier[es] = good
        support = np.bincount(loc[good].ravel(), minlength=len(g))
        conf = np.nonzero((support >= cfg.min_support) & np.isfinite(T_abs[:, 0, 0]))[0]
        for i in conf:
            for j in conf:
                if i != j:
                    pairs.append((int(g[i]), int(g[j])))
                    Ts.append(T_abs[i] @ invert(T_abs[j]))
    out = PoseGraphTargets(np.array(pairs, dtype=np.int64).reshape(-1, 2), np.array(Ts, dtype=np.float64).reshape(-1, 4, 4))
    return out, inlier


def estimate_edges(estimator: Any, cache: dict, edges: np.ndarray, cfg: PoseGraphConfig,
                   done: Mapping[int, tuple[np.ndarray, float]] | None = None, on_batch: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """The estimator's pose ``T_b_a`` and verification score per edge, from the cached points (no pose read).

    Args:
        estimator: a :class:`cogpose.estimator.PoseEstimator` (its model and postprocessor).
        cache: a loaded view cache; edges: ``[E, 2]``; done: edges already estimated (``{k: (T, score)}``,
            a resumed build); on_batch: called with ``({k: (T, score)}, )`` after each batch (the journal).
    Returns:
        ``T [E, 4, 4]`` float64, ``score [E]`` float64.
    """
    from torch.utils.data import default_collate
    from tqdm import tqdm

    from cogpose.data.view_cache import CachedPairDataset
    from cogpose.geometry.transforms import invert_rt, make_transform
    from cogpose.train.trainer import cached_post_batch

    # ignore_poses: the samples carry no pose at all (what makes the build label-free)
    ds = CachedPairDataset(cache, n_fine=cfg.n_fine, n_coarse=cfg.n_coarse, ignore_poses=True, min_valid=1)
    E = len(edges)
    T = np.full((E, 4, 4), np.nan)
    score = np.full(E, -1.0)
    for k, (Tk, sk) in (done or {}).items():
        T[k], score[k] = Tk, sk
    todo = [k for k in range(E) if not (done and k in done)]
    model = estimator.model.eval()
    for b0 in tqdm(range(0, len(todo), cfg.batch_size), desc="pose graph edges", unit="batch"):
        ks = todo[b0: b0 + cfg.batch_size]
        # one generator per edge: its points do not depend on which edges share its batch (resumable)
        samples = [ds.sample(int(edges[k, 1]), int(edges[k, 0]), torch.Generator().manual_seed(cfg.seed * 1000003 + k))
                   for k in ks]  # fmt: skip
        batch = default_collate(samples)
        if "T_q_r" in batch:
            raise InputError("pose graph: the edge batch carries a pose; it must not")
        with torch.no_grad():
            out = model(batch)
            R_rq, t_rq, sc, _ = estimator.postprocessor.from_network(out, cached_post_batch(batch))
        R_qr, t_qr = invert_rt(R_rq.double(), t_rq.double())
        Tb = make_transform(R_qr, t_qr).numpy()
        new = {}
        for j, k in enumerate(ks):
            T[k], score[k] = Tb[j], float(sc[j])
            new[k] = (Tb[j], float(sc[j]))
        if on_batch is not None:
            on_batch(new)
    return T, score


def _extent(cache: dict, groups: Sequence[np.ndarray]) -> dict[int, float]:
    """Per view: the diagonal of the capture's first view's valid points' bounding box (mm)."""
    out = {}
    for g in groups:
        i = int(g[0])
        p = cache["points"][i][cache["valid"][i]]
        d = float((p.max(0).values - p.min(0).values).norm()) if len(p) else 1.0
        out.update({int(v): d for v in g})
    return out


def frames_per_capture_of(cache_dir: str | Path) -> int:
    """``views_per_scene`` of the renders a view cache was made from (``synth_config.json`` beside it) when their
    cameras are a camera path (``camera_step_deg`` > 0), else 0 (one recording per shard prefix)."""
    cfg = Path(cache_dir).parent / "synth_config.json"
    if not cfg.is_file():
        return 0
    d = json.loads(cfg.read_text())
    return int(d.get("views_per_scene", 1)) if float(d.get("camera_step_deg", 0.0)) > 0 else 0


def build_pose_graph(cache: dict, estimator: Any, cfg: PoseGraphConfig | None = None,
                     journal: str | Path | None = None, read: Sequence[str | Path] = (),
                     part: tuple[int, int] | None = None) -> PoseGraphTargets | None:
    """Edges, averaging and targets over every capture of ``cache`` (see the module docstring).

    Args:
        journal: a ``.jsonl`` file the finished edge estimates are appended to; with ``read`` (more journals,
            e.g. the parts') a stopped build resumes from them.
        part: ``(i, n)``: estimate only the edges ``k`` with ``k % n == i`` (one of ``n`` processes) and return
            None; a last call without ``part`` reading every part's journal composes the targets.
    """
    from cogpose.eval.runner import read_jsonl  # a torn last line (a kill mid-write) is ignored

    cfg = cfg or PoseGraphConfig()
    groups = captures(cache["name"], cache["obj_id"].numpy(), cfg.min_frames, cfg.frames_per_capture)
    if not groups:
        raise InputError(f"pose graph: no capture with >= {cfg.min_frames} views of one object in one recording")
    edges = near_pairs(groups, cfg.max_gap)
    done: dict[int, tuple[np.ndarray, float]] = {}
    for path in [*read, *([journal] if journal is not None else [])]:
        for r in read_jsonl(path):
            k = int(r["k"])
            if k < len(edges) and [int(r["a"]), int(r["b"])] == edges[k].tolist():
                done[k] = (np.array(r["T"], dtype=np.float64), float(r["score"]))
    if part is not None:
        i, n = int(part[0]), int(part[1])
        if not 0 <= i < n:
            raise InputError(f"part: expected i/n with 0 <= i < n, got {i}/{n}")
        skip = {k: (np.full((4, 4), np.nan), -1.0) for k in range(len(edges)) if k % n != i}
        done = {**skip, **done}
    fh = None
    if journal is not None:
        Path(journal).parent.mkdir(parents=True, exist_ok=True)
        fh = open_append(journal)

    def write(new: Mapping[int, tuple[np.ndarray, float]]) -> None:
        if fh is None:
            return
        for k, (Tk, sk) in new.items():
            fh.write(json.dumps({"k": int(k), "a": int(edges[k, 0]), "b": int(edges[k, 1]), "score": sk,
                                 "T": Tk.tolist()}) + "\n")  # fmt: skip
        fh.flush()

    try:
        T, score = estimate_edges(estimator, cache, edges, cfg, done, write)
    finally:
        if fh is not None:
            fh.close()
    if part is not None:
        return None
    ok = score >= cfg.min_score
    out, keep = compose_captures(groups, edges, T, ok, score, _extent(cache, groups), cfg)
    out.edges = {"pairs": edges, "T": T, "score": score, "verified": ok, "kept": keep}
    out.config = asdict(cfg)
    out.names = [str(n) for n in cache["name"]]
    return out


def target_errors(targets: PoseGraphTargets, cache: dict) -> np.ndarray:
    """``[P, 2]`` rotation error (deg) of each target against GT, and the GT rotation (deg): monitoring only."""
    pose = cache["pose"].double().numpy()
    q, r = targets.pairs[:, 0], targets.pairs[:, 1]
    gt = pose[q] @ invert(pose[r])
    err = rotation_angle_deg(np.swapaxes(targets.T[:, :3, :3], -1, -2) @ gt[:, :3, :3])
    return np.stack([err, rotation_angle_deg(gt[:, :3, :3])], 1)


def main(argv: Sequence[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m cogpose.train.pose_graph", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", required=True, help="a view cache folder (e.g. data/wide/video/cache_xfeat_mnv2)")
    ap.add_argument("--checkpoint", required=True, help="the label-free checkpoint whose pseudo poses make the edges")
    ap.add_argument("--out", required=True, help="targets file (.pt); OUT.edges*.jsonl are the resumable journals")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--report", action="store_true", help="print the targets' errors against GT (monitoring only)")
    ap.add_argument("--part", default="", help="I/N: estimate only every N-th edge from the I-th (N processes side by "
                                               "side); then run once without --part to compose")
    for f in PoseGraphConfig.__dataclass_fields__.values():
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    from cogpose.data.view_cache import load_view_cache
    from cogpose.estimator import PoseEstimator

    cfg = PoseGraphConfig(**{k: getattr(args, k) for k in PoseGraphConfig.__dataclass_fields__})
    if cfg.frames_per_capture == 0:
        cfg.frames_per_capture = frames_per_capture_of(args.cache)
    base = PoseEstimator.from_pretrained(args.checkpoint, device="cpu")
    # the trainer's pseudo-pose estimator settings (cogpose.train.trainer.Trainer._setup)
    est = PoseEstimator(base.model.eval(), base.backbone, device="cpu", backbone_name=base.backbone_name,
                        post={"polish": True, "n_hypotheses": cfg.n_hypotheses, "early_exit": 0.0},
                        seed=cfg.seed)  # fmt: skip
    cache = load_view_cache(args.cache)
    out_path = Path(args.out)
    journals = sorted(out_path.parent.glob(out_path.name + ".edges*.jsonl"))
    part = tuple(int(x) for x in args.part.split("/")) if args.part else None
    if part is not None and len(part) != 2:
        raise InputError(f"--part: expected I/N, got {args.part!r}")
    own = out_path.parent / (out_path.name + (f".edges.{part[0]}.jsonl" if part else ".edges.jsonl"))
    out = build_pose_graph(cache, est, cfg, journal=own, read=journals, part=part)
    if out is None:
        print(f"part {args.part}: edges written to {own}; compose with the same command without --part")
        return
    out.config["checkpoint"] = str(args.checkpoint)
    path = out.save(args.out)
    e = out.edges
    print(f"{len(e['pairs'])} edges, {int(e['verified'].sum())} verified, {int(e['kept'].sum())} confirmed; "
          f"{len(out.pairs)} targets; wrote {path}")
    if args.report and len(out.pairs):
        err = target_errors(out, cache)
        from cogpose.data.view_cache import ROTATION_BINS

        print("| target rotation (GT) | targets | median error [deg] | < 10 deg |")
        print("|---|---:|---:|---:|")
        for lo, hi in ROTATION_BINS:
            m = (err[:, 1] >= lo) & (err[:, 1] < hi)
            if m.any():
                print(f"| {lo:.0f}-{hi:.0f} | {int(m.sum())} | {np.median(err[m, 0]):.1f} | {(err[m, 0] < 10).mean():.2f} |")
        ke = out.edges["kept"]
        if ke.any():
            tmp = PoseGraphTargets(e["pairs"][ke][:, ::-1].copy(), e["T"][ke])
            ee = target_errors(tmp, cache)
            print(f"confirmed edges: median error {np.median(ee[:, 0]):.1f} deg, {(ee[:, 0] < 10).mean():.2f} under 10 deg")


if __name__ == "__main__":
    main()
