"""Pairs that one reference cannot decide, and their decidable twins: each held-out mesh seen from opposite sides.

The yardstick's views look at objects resting on a table from above (elevation 10-80 deg), so even pairs 180 deg
apart share the top: almost none shares less than a tenth of its surface. A reference from another video often
sees the other side of the object (the back of a box, the far side of a bottle). :func:`opposite_view_pairs`
renders such pairs directly: for each mesh of a ``cogpose synth`` folder (the held-out validation meshes) and
each of ``per_object`` random directions ``d`` (object frame), a reference from ``d`` and

* ``"opposite"``: a query from ``-d`` (the two views share only their silhouette rims);
* ``"near"``: a query 20-60 deg from ``d`` about a random axis (decidable: most surface shared),

floating objects (no table, no distractors), 640 x 480, the camera 2.2 object diameters away, exact depth. The
held-out meshes' symmetries come from their geometry alone, so a printed box seen from both sides counts as
solved by its flip; :func:`procedural_objects` gives objects whose texture has no symmetry, the kind one
reference cannot decide. The estimator's ``ambiguous`` flag is calibrated on these with the yardstick's pairs
(docs/RESULTS.md), never on real pairs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["opposite_view_pairs", "procedural_objects"]


def _camera(direction: np.ndarray, centre: np.ndarray, distance: float, up: np.ndarray) -> np.ndarray:
    """``T_cam_model [4, 4]`` of an OpenCV camera at ``centre + distance * direction`` looking at ``centre``."""
    from cogpose.demo_scene import look_at

    return look_at(centre + distance * direction, centre, up=tuple(up))


def _render(obj: Any, T: np.ndarray, name: str, rng: np.random.Generator):
    from cogpose.data.views import RGBDView
    from cogpose.synth.renderer import Light, render_scene

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    light_dir = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -1.0])
    out = render_scene([(obj, T)], K, 640, 480, Light(light_dir / np.linalg.norm(light_dir), np.ones(3)))
    mask = out.inst == 0
    rgb = (np.clip(out.rgb, 0, 1) * 255).astype(np.uint8)
    return RGBDView(rgb, np.where(mask, out.depth, 0).astype(np.float32), K, mask, pose=T, obj_id=int(obj.obj_id),
                    name=name)  # fmt: skip


def _objects_of(shards: str | Path) -> list[tuple[Any, np.ndarray | None, str]]:
    """``(object, symmetry rotations, name)`` of the meshes of a ``cogpose synth`` folder (balls left out)."""
    from cogpose.eval.wide import synth_symmetries
    from cogpose.synth.writer import ObjectLibrary, SynthConfig

    params = json.loads((Path(shards) / "synth_config.json").read_text())
    params.pop("format_version", None)
    lib = ObjectLibrary(SynthConfig(**params))
    syms, names, degenerate = synth_symmetries([shards])
    objs = [lib.get(i) for i in range(len(lib))]
    return [(o, syms.get(int(o.obj_id)), names[int(o.obj_id)]) for o in objs if int(o.obj_id) not in degenerate]


def procedural_objects(n: int) -> list[tuple[Any, None, str]]:
    """``n`` held-out procedural objects (:mod:`cogpose.synth.procedural`, the validation split) whose solid texture
    is smooth noise or dots: a texture without symmetry, so the object has none (``None``: identity only) even
    where its shape has one (boxes, bottles, prisms). Seen from opposite sides such an object is what one
    reference cannot decide: the shape fits the flip, and the far side's texture is not in the reference."""
    from cogpose.synth.writer import ObjectLibrary, SynthConfig

    lib = ObjectLibrary(SynthConfig(meshes="procedural", split="val", num_images=20 * n, views_per_object=1))
    out = []
    for i in range(len(lib)):
        o = lib.get(i)
        if o.solid is not None and o.solid.kind in ("noise", "dots"):
            out.append((o, None, o.name))
        if len(out) >= n:
            break
    return out


def opposite_view_pairs(shards: str | Path | None = None, per_object: int = 6, seed: int = 0, min_points: int = 500,
                        objects: list | None = None) -> list[dict]:
    """The module's pairs for the meshes of the ``cogpose synth`` folder ``shards`` (rebuilt from its
    ``synth_config.json``) or for ``objects`` (``(object, sym_R, name)``, e.g. :func:`procedural_objects`), in the
    form of ``benchmarks/bench_wide.py``'s pairs: ``id``, ``query``, ``reference`` (:class:`RGBDView` with GT
    ``pose``), ``rotation_deg``, ``bin``, ``obj_id``, ``sym_R`` (the object's symmetries) and ``kind``
    (``"opposite"`` / ``"near"``). Objects whose rotation is undefined (balls) are left out, as are views with
    fewer than ``min_points`` object pixels. Deterministic for a ``seed``."""
    from cogpose.demo_scene import _axis_angle
    from cogpose.eval.wide import WIDE_BINS, bin_label, pair_rotation_deg

    objs = objects if objects is not None else _objects_of(shards)
    rng = np.random.default_rng(seed)
    pairs = []
    for obj, sym_R, name in objs:
        oid = int(obj.obj_id)
        v = obj.vertices.astype(np.float64)
        centre = 0.5 * (v.min(0) + v.max(0))
        dist = 2.2 * obj.diameter
        for k in range(per_object):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            ref = _render(obj, _camera(d, centre, dist, rng.normal(size=3)), f"{name}/{k}/ref", rng)
            axis = np.cross(d, rng.normal(size=3))
            d_near = _axis_angle(axis, np.deg2rad(rng.uniform(20.0, 60.0))) @ d
            for kind, dq in (("opposite", -d), ("near", d_near)):
                q = _render(obj, _camera(dq, centre, dist, rng.normal(size=3)), f"{name}/{k}/{kind}", rng)
                if q.mask.sum() < min_points or ref.mask.sum() < min_points:
                    continue
                rot = pair_rotation_deg(q.pose, ref.pose)
                pairs.append({
                    "id": f"{kind}:{name}/{k}", "query": q, "reference": ref, "rotation_deg": rot,
                    "bin": bin_label(next(b for b in WIDE_BINS if b[0] <= rot < b[1] or b == WIDE_BINS[-1])),
                    "obj_id": oid, "sym_R": sym_R, "kind": kind,
                })  # fmt: skip
    return pairs
