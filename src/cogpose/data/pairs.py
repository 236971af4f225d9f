"""Single-reference pairing: one reference view per query instance, the pairs JSON, and pose composition.

Protocol (:func:`make_pairs`)
-----------------------------
* **Queries**: every target instance. With ``test_targets_bop19.json`` (default) a target
  ``(scene_id, im_id, obj_id, inst_count)`` contributes the ``inst_count`` most visible GT instances of
  ``obj_id`` in that image (BOP19 defines ``inst_count`` as the number with ``visib_fract >= 0.1``; the file is
  taken as authoritative even where ``scene_gt_info.json`` disagrees, as for 13 LM-O targets). Without a targets file (or ``use_targets=False``) every GT instance with
  ``visib_fract >= min_visib_query`` is a query.
* **Reference**: ONE GT instance of the same object from a *different image*, with
  ``visib_fract >= min_visib_reference`` (default 0.5). Candidates from another scene are preferred: if any
  exists, the reference is drawn among those only; otherwise among other images of the query's scene. With
  ``require_files`` (default) a candidate needs its rgb, depth and mask files on disk. If no candidate reaches
  ``min_visib_reference``, the most visible instance of another image is used (preferring another scene) and
  the pair is flagged ``"fallback": true``; a query whose object appears in no other image is listed under
  ``"skipped"``.
* **Determinism**: the draw for a query uses ``numpy.random.default_rng([seed, scene_id, im_id, gt_id])`` over
  the candidates sorted by ``(scene_id, im_id, gt_id)``, so it depends only on the seed, the query and the
  candidate set - not on the order in which queries are processed.

Difficulty measures recorded per pair (both from GT; used to bin results)
-------------------------------------------------------------------------
* ``rotation_deg``: geodesic angle of the GT relative rotation ``R_q_r = R_q_model R_r_model^T`` (symmetries are
  ignored); ``viewpoint_deg``: angle between the two viewing directions (model bounding-box centre -> camera
  centre) in the model frame, which ignores in-plane rotation.
* ``overlap``: fraction of query points that have a reference point within ``overlap_threshold_mm`` after GT
  alignment. Both clouds are the back-projected depth inside the visible masks (``mask_visib``); the reference
  cloud is mapped into the query camera with the GT ``T_q_r``. The threshold is
  ``max(OVERLAP_FACTOR * diameter, OVERLAP_MIN_MM)`` = max(0.05 x object diameter, 5 mm): measured real
  depth errors are ~2 mm per view (shared/data/README.md), so two noisy samplings of the same surface
  are a few mm apart, while 5 % of the diameter stays well below the object size. ``overlap_reference`` is the
  same fraction for the reference points. Query clouds are subsampled to ``OVERLAP_MAX_POINTS`` (seeded). Both
  are ``null`` when depth or masks are unavailable.

Pose composition
----------------
A method returns ``T_q_r`` (reference camera -> query camera, mm). With the reference's GT model -> camera pose
``T_r_model``, the query's model -> camera pose (what BOP metrics score) is
``T_q_model = T_q_r @ T_r_model`` (:func:`compose_query_pose`). Conversely the GT relative pose is
``T_q_r = T_q_model @ inv(T_r_model)`` (:func:`relative_pose`).

Pairs JSON (``version`` 1)
--------------------------
::

    {"format": "cogpose-pairs", "version": 1,
     "dataset": "<root>", "split": "test", "created_by": "cogpose 0.1.0",
     "params": {"seed": 0, "min_visib_query": 0.1, "min_visib_reference": 0.5, "query_source": "targets",
                "prefer_other_scene": true, "require_files": true,
                "overlap": {"factor": 0.05, "min_mm": 5.0, "mask": "visib"}},
     "pairs": [{"query":     {"scene_id": 48, "im_id": 1, "gt_id": 0, "obj_id": 2, "visib_fract": 0.93},
                "reference": {"scene_id": 50, "im_id": 7, "gt_id": 3, "obj_id": 2, "visib_fract": 0.88},
                "same_scene": false, "fallback": false,
                "rotation_deg": 63.2, "viewpoint_deg": 41.0,
                "overlap": 0.52, "overlap_reference": 0.47, "overlap_threshold_mm": 13.5,
                "T_q_r": [[...4x4, mm...]]}],
     "skipped": [{"query": {...}, "reason": "..."}]}

User-supplied files need only ``version`` and ``pairs`` with ``query`` / ``reference`` holding ``scene_id``,
``im_id`` and ``gt_id`` (the query may give ``obj_id`` instead of ``gt_id`` when it has no GT); every other
field is optional.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from cogpose.data.bop import BopDataset, InstanceRef
from cogpose.errors import InputError
from cogpose.io import atomic_write_text

__all__ = [
    "PAIRS_FORMAT",
    "PAIRS_VERSION",
    "OVERLAP_FACTOR",
    "OVERLAP_MIN_MM",
    "InstanceRef",  # defined in cogpose.data.bop, re-exported
    "Pair",
    "PairSet",
    "make_pairs",
    "read_pairs",
    "write_pairs",
    "compose_query_pose",
    "relative_pose",
    "overlap_ratio",
    "viewpoint_angle_deg",
]

PAIRS_FORMAT = "cogpose-pairs"
PAIRS_VERSION = 1
#: overlap distance = max(OVERLAP_FACTOR * diameter, OVERLAP_MIN_MM)
OVERLAP_FACTOR = 0.05
OVERLAP_MIN_MM = 5.0
OVERLAP_MAX_POINTS = 4096


# ------------------------------------------------------------------------------------------------ records
@dataclass
class Pair:
    """A query instance, its single reference, and GT difficulty measures (``None`` when unknown)."""

    query: InstanceRef
    reference: InstanceRef
    rotation_deg: float | None = None
    viewpoint_deg: float | None = None
    overlap: float | None = None
    overlap_reference: float | None = None
    overlap_threshold_mm: float | None = None
    T_q_r: np.ndarray | None = None  # [4, 4] GT reference camera -> query camera (mm)
    fallback: bool = False

    @property
    def same_scene(self) -> bool:
        return self.query.scene_id == self.reference.scene_id

    def to_json(self) -> dict:
        def r(x: float | None, nd: int = 4) -> float | None:
            return None if x is None else round(float(x), nd)

        return {
            "query": self.query.to_json(),
            "reference": self.reference.to_json(),
            "same_scene": self.same_scene,
            "fallback": self.fallback,
            "rotation_deg": r(self.rotation_deg),
            "viewpoint_deg": r(self.viewpoint_deg),
            "overlap": r(self.overlap),
            "overlap_reference": r(self.overlap_reference),
            "overlap_threshold_mm": r(self.overlap_threshold_mm),
            "T_q_r": None if self.T_q_r is None else np.asarray(self.T_q_r, dtype=np.float64).tolist(),
        }

    @classmethod
    def from_json(cls, d: Any, name: str) -> "Pair":
        if not isinstance(d, dict) or "query" not in d or "reference" not in d:
            raise InputError(f"{name}: a pair needs 'query' and 'reference'")
        q = InstanceRef.from_json(d["query"], f"{name}.query", need_gt=False)
        ref = InstanceRef.from_json(d["reference"], f"{name}.reference", need_gt=True)
        T = d.get("T_q_r")
        if T is not None:
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise InputError(f"{name}.T_q_r: expected a finite 4x4 matrix")

        def f(key: str) -> float | None:
            v = d.get(key)
            return None if v is None else float(v)

        return cls(q, ref, f("rotation_deg"), f("viewpoint_deg"), f("overlap"), f("overlap_reference"),
                   f("overlap_threshold_mm"), T, bool(d.get("fallback", False)))


@dataclass
class PairSet:
    """The pairs of one dataset split plus the parameters that produced them."""

    pairs: list[Pair]
    dataset: str = ""
    split: str = ""
    params: dict = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.pairs)

    def __iter__(self) -> Iterator[Pair]:
        return iter(self.pairs)

    def __getitem__(self, i: int) -> Pair:
        return self.pairs[i]

    def by_query(self) -> dict[tuple[int, int, int], Pair]:
        """Index ``(scene_id, im_id, gt_id) -> Pair``."""
        return {p.query.key: p for p in self.pairs}

    def to_json(self) -> dict:
        from cogpose import __version__

        return {
            "format": PAIRS_FORMAT,
            "version": PAIRS_VERSION,
            "dataset": self.dataset,
            "split": self.split,
            "created_by": f"cogpose {__version__}",
            "params": self.params,
            "pairs": [p.to_json() for p in self.pairs],
            "skipped": self.skipped,
        }

    def save(self, path: str | Path) -> Path:
        return write_pairs(path, self)


def write_pairs(path: str | Path, pairs: PairSet) -> Path:
    """Write a :class:`PairSet` as pairs JSON (atomically, :func:`cogpose.io.atomic_write_text`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = pairs.to_json()
    # header fields indented, then one pair (or skipped entry) per line: readable and diff-friendly
    lines = ["{"]
    for key, value in data.items():
        if key in ("pairs", "skipped"):
            continue
        lines.append(f" {json.dumps(key)}: {json.dumps(value)},")
    for key in ("pairs", "skipped"):
        items = [f"  {json.dumps(x)}" for x in data[key]]
        body = ",\n".join(items)
        lines.append(f" {json.dumps(key)}: [" + (f"\n{body}\n ]" if items else "]") + ("," if key == "pairs" else ""))
    lines.append("}")
    atomic_write_text("\n".join(lines) + "\n", path)
    return path


def read_pairs(path: str | Path) -> PairSet:
    """Read and validate a pairs JSON (see the module docstring for the schema)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: invalid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with 'version' and 'pairs'")
    fmt = data.get("format", PAIRS_FORMAT)
    if fmt != PAIRS_FORMAT:
        raise InputError(f"{path}: format is {fmt!r}, expected {PAIRS_FORMAT!r}")
    if "version" not in data:
        raise InputError(f"{path}: version missing (this cogpose reads version {PAIRS_VERSION})")
    if data["version"] != PAIRS_VERSION:
        raise InputError(f"{path}: unsupported pairs version {data['version']!r} (this cogpose reads version {PAIRS_VERSION})")
    if not isinstance(data.get("pairs"), list):
        raise InputError(f"{path}: 'pairs' must be a list")
    pairs = [Pair.from_json(p, f"{path}: pairs[{i}]") for i, p in enumerate(data["pairs"])]
    seen: set[tuple[int, int, int]] = set()
    for i, p in enumerate(pairs):
        if p.query.gt_id is not None:
            if p.query.key in seen:
                raise InputError(f"{path}: pairs[{i}]: query {p.query.key} appears twice")
            seen.add(p.query.key)
        if (p.query.scene_id, p.query.im_id) == (p.reference.scene_id, p.reference.im_id):
            raise InputError(f"{path}: pairs[{i}]: reference is in the query's own image")
    return PairSet(pairs, str(data.get("dataset", "")), str(data.get("split", "")), dict(data.get("params") or {}),
                   list(data.get("skipped") or []))


# ------------------------------------------------------------------------------------------------ geometry
def compose_query_pose(T_q_r: Any, T_r_model: Any) -> Any:
    """Query model -> camera pose from an estimated reference->query relative pose and the reference GT pose.

    ``T_q_model = T_q_r @ T_r_model``; ``T_q_r [..., 4, 4]`` and ``T_r_model [..., 4, 4]`` in mm, numpy or torch.
    """
    from cogpose.geometry.transforms import compose

    return compose(T_q_r, T_r_model)


def relative_pose(T_q_model: Any, T_r_model: Any) -> Any:
    """GT relative pose reference camera -> query camera: ``T_q_r = T_q_model @ inv(T_r_model)`` ``[..., 4, 4]``.

    Uses the general matrix inverse, not the rigid one (``R^T``): BOP GT rotations are not exactly orthonormal
    (YCB-V ~2e-6, LM-O up to ~1e-2), and only the exact inverse makes ``compose_query_pose(T_q_r, T_r_model)``
    reproduce ``T_q_model`` to rounding error. numpy or torch, any batch shape.
    """
    from cogpose.geometry.transforms import compose

    if isinstance(T_r_model, np.ndarray) or not hasattr(T_r_model, "dtype"):
        T_r = np.asarray(T_r_model, dtype=np.float64)
        return compose(np.asarray(T_q_model, dtype=np.float64), np.linalg.inv(T_r))
    import torch

    return compose(T_q_model, torch.linalg.inv(T_r_model))


def viewpoint_angle_deg(T_q_model: np.ndarray, T_r_model: np.ndarray, center: np.ndarray | None = None) -> float:
    """Angle (deg) between the directions from the object centre (model frame, mm) to the two camera centres."""
    c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
    dirs = []
    for T in (T_q_model, T_r_model):
        R, t = np.asarray(T[:3, :3], dtype=np.float64), np.asarray(T[:3, 3], dtype=np.float64)
        cam = -R.T @ t  # camera centre in model coordinates
        v = cam - c
        dirs.append(v / max(np.linalg.norm(v), 1e-12))
    return float(np.degrees(np.arccos(np.clip(dirs[0] @ dirs[1], -1.0, 1.0))))


def overlap_ratio(points_a: np.ndarray, points_b: np.ndarray, threshold: float) -> float:
    """Fraction of ``points_a [N, 3]`` with a point of ``points_b [M, 3]`` within ``threshold`` (same frame)."""
    from scipy.spatial import cKDTree

    if len(points_a) == 0:
        return 0.0
    if len(points_b) == 0:
        return 0.0
    d, _ = cKDTree(np.asarray(points_b, dtype=np.float64)).query(np.asarray(points_a, dtype=np.float64), k=1,
                                                                   distance_upper_bound=threshold)
    return float(np.mean(np.isfinite(d)))


# ------------------------------------------------------------------------------------------------ pairing
def _query_instances(ds: BopDataset, use_targets: bool, min_visib_query: float) -> tuple[list[InstanceRef], str]:
    targets = ds.targets() if use_targets and ds.has_targets() else None
    out: list[InstanceRef] = []
    if targets:
        for tg in sorted(targets, key=lambda d: (d["scene_id"], d["im_id"], d["obj_id"])):
            scene, im, obj = int(tg["scene_id"]), int(tg["im_id"]), int(tg["obj_id"])
            insts = [i for i in ds.instances_in_image(scene, im) if i.obj_id == obj]
            # the targets file is authoritative: its inst_count instances are the most visible ones, even where
            # an older gt_info put one below the threshold (13 LM-O targets are below 0.1 in scene_gt_info)
            insts.sort(key=lambda i: (-(i.visib_fract if i.visib_fract is not None else 1.0), i.gt_id))
            n = int(tg.get("inst_count", len(insts)))
            out.extend(insts[:n])
        return out, "targets"
    for inst in ds.instances():
        if inst.visib_fract is None or inst.visib_fract >= min_visib_query:
            out.append(inst)
    return out, "gt"


def make_pairs(
    ds: BopDataset,
    seed: int = 0,
    min_visib_reference: float = 0.5,
    min_visib_query: float = 0.1,
    use_targets: bool = True,
    prefer_other_scene: bool = True,
    require_files: bool = True,
    compute_overlap: bool = True,
    progress: bool = False,
) -> PairSet:
    """Choose one reference per query instance of a BOP dataset (protocol in the module docstring)."""
    if seed < 0:
        raise InputError(f"seed: must be >= 0, got {seed}")
    queries, source = _query_instances(ds, use_targets, min_visib_query)
    # candidate references per object, sorted for determinism
    by_obj: dict[int, list[InstanceRef]] = {}
    for inst in ds.instances():
        if require_files and not ds.has_files(inst.scene_id, inst.im_id, inst.gt_id):
            continue
        by_obj.setdefault(int(inst.obj_id), []).append(inst)
    for lst in by_obj.values():
        lst.sort(key=lambda i: i.key)

    cache: dict[tuple[int, int, int], np.ndarray | None] = {}
    pairs: list[Pair] = []
    skipped: list[dict] = []
    it: Iterable[InstanceRef] = queries
    if progress:
        from tqdm import tqdm

        it = tqdm(queries, desc="pairs", unit="query")
    for q in it:
        others = [c for c in by_obj.get(int(q.obj_id), []) if (c.scene_id, c.im_id) != (q.scene_id, q.im_id)]
        if not others:
            skipped.append({"query": q.to_json(), "reason": f"object {q.obj_id} appears in no other image" + (" with rgb/depth/mask on disk" if require_files else "")})
            continue

        def vis(c: InstanceRef) -> float:
            return 1.0 if c.visib_fract is None else float(c.visib_fract)

        good = [c for c in others if vis(c) >= min_visib_reference]
        fallback = not good
        pool = good if good else others
        if prefer_other_scene:
            other_scene = [c for c in pool if c.scene_id != q.scene_id]
            if other_scene:
                pool = other_scene
        if fallback:
            best = max(vis(c) for c in pool)
            pool = [c for c in pool if vis(c) == best]
        rng = np.random.default_rng([int(seed), q.scene_id, q.im_id, q.gt_id if q.gt_id is not None else 0])
        ref = pool[int(rng.integers(len(pool)))]
        pair = Pair(q, ref, fallback=fallback)
        _annotate(ds, pair, compute_overlap, cache, seed)
        pairs.append(pair)
    params = {
        "seed": int(seed),
        "min_visib_query": float(min_visib_query),
        "min_visib_reference": float(min_visib_reference),
        "query_source": source,
        "prefer_other_scene": bool(prefer_other_scene),
        "require_files": bool(require_files),
        "overlap": {"factor": OVERLAP_FACTOR, "min_mm": OVERLAP_MIN_MM, "mask": "visib", "max_points": OVERLAP_MAX_POINTS}
        if compute_overlap else None,
    }
    return PairSet(pairs, dataset=str(ds.root), split=ds.split, params=params, skipped=skipped)


def _cloud(ds: BopDataset, inst: InstanceRef, cache: dict) -> np.ndarray | None:
    if inst.key not in cache:
        if not ds.has_files(inst.scene_id, inst.im_id, inst.gt_id):
            cache[inst.key] = None
        else:
            pts, _ = ds.points(inst.scene_id, inst.im_id, inst.gt_id, mask="visib")
            cache[inst.key] = pts.astype(np.float64)
        if len(cache) > 64:  # bound memory: drop the oldest entry
            cache.pop(next(iter(cache)))
    return cache[inst.key]


def _annotate(ds: BopDataset, pair: Pair, compute_overlap: bool, cache: dict, seed: int) -> None:
    """Fill the GT difficulty measures of ``pair`` in place."""
    from cogpose.geometry.transforms import apply_transform, rotation_error_deg

    q, r = pair.query, pair.reference
    if q.gt_id is None:
        return
    T_q = ds.pose(q.scene_id, q.im_id, q.gt_id)
    T_r = ds.pose(r.scene_id, r.im_id, r.gt_id)
    T_q_r = relative_pose(T_q, T_r)
    pair.T_q_r = T_q_r
    pair.rotation_deg = float(rotation_error_deg(T_q[:3, :3], T_r[:3, :3]))
    info = ds.models_info.get(int(q.obj_id), {}) if q.obj_id is not None else {}
    center = None
    if all(k in info for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")):
        center = np.array([info["min_x"] + info["size_x"] / 2, info["min_y"] + info["size_y"] / 2,
                           info["min_z"] + info["size_z"] / 2])
    pair.viewpoint_deg = viewpoint_angle_deg(T_q, T_r, center)
    if not compute_overlap or "diameter" not in info:
        return
    thr = max(OVERLAP_FACTOR * float(info["diameter"]), OVERLAP_MIN_MM)
    pq, pr = _cloud(ds, q, cache), _cloud(ds, r, cache)
    if pq is None or pr is None:
        return
    pr_in_q = apply_transform(T_q_r, pr)
    pq_in_r = apply_transform(relative_pose(T_r, T_q), pq)
    rng = np.random.default_rng([int(seed), q.scene_id, q.im_id, q.gt_id, 1])
    sq = pq if len(pq) <= OVERLAP_MAX_POINTS else pq[rng.choice(len(pq), OVERLAP_MAX_POINTS, replace=False)]
    sr = pq_in_r
    pr_sub = pr if len(pr) <= OVERLAP_MAX_POINTS else pr[rng.choice(len(pr), OVERLAP_MAX_POINTS, replace=False)]
    pair.overlap = overlap_ratio(sq, pr_in_q, thr)
    pair.overlap_reference = overlap_ratio(pr_sub, sr, thr)
    pair.overlap_threshold_mm = thr
    if not math.isfinite(pair.overlap):  # pragma: no cover - defensive
        pair.overlap = None
