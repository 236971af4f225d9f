"""Rendered table scenes with several objects, for the detector's tests and its threshold calibration.

:func:`table_objects_scene` puts procedural objects (:func:`cogpose.synth.procedural.procedural_object`) on a
checkered table and ray-casts (:func:`cogpose.synth.renderer.render_scene`) two images:

* the **reference**: the target object alone, from one camera, with its mask;
* the **scene**, from another camera (another azimuth and elevation): the target (unless ``target_present`` is
  false), a **look-alike** (the target's own mesh and texture scaled by ``lookalike_scale``: the same colours and
  shape, another size) and ``n_distractors`` other objects.

The depth gets the synth package's sensor model at half strength (OpenCV) or stays exact without OpenCV. Needs
open3d (the ``render`` extra) like the renderer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["SyntheticScene", "table_objects_scene"]


@dataclass
class SyntheticScene:
    """``scene`` / ``reference`` :class:`~cogpose.data.views.RGBDView` (the scene's mask is the target's visible
    pixels, empty when absent) and the look-alike's visible mask ``lookalike_mask bool [H, W]``."""

    scene: object
    reference: object
    target_mask: np.ndarray
    lookalike_mask: np.ndarray


def _scaled(obj, size_mm: float, name: str, obj_id: int):
    v = obj.vertices.astype(np.float64)
    s = size_mm / float(np.linalg.norm(v.max(0) - v.min(0)))
    # the same solid texture (evaluated at model points, so its pattern keeps its size in mm)
    return dataclasses.replace(obj, vertices=(v * s).astype(np.float32), name=name, obj_id=obj_id), s


def _pose_on_table(obj, yaw: float, xy: tuple[float, float]) -> np.ndarray:
    from cogpose.demo_scene import _axis_angle
    from cogpose.synth.scene import _rest_on_plane

    R = _axis_angle(np.array([0.0, 0.0, 1.0]), yaw) @ _axis_angle(np.array([0.2, -0.6, 0.75]), np.deg2rad(50.0))
    return _rest_on_plane(obj, R, np.asarray(xy, dtype=np.float64))


def _render(objects, T_cam_world: np.ndarray, K: np.ndarray, width: int, height: int, rng: np.random.Generator,
            noise: bool):
    from cogpose.synth.multiview import _table_colour
    from cogpose.synth.renderer import Light, render_scene

    T_wc = np.linalg.inv(T_cam_world)
    half = 5000.0
    corners = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    plane = (corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3],
             lambda p_cam: _table_colour(p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]))
    light_w = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])
    light = Light(direction_cam=T_cam_world[:3, :3] @ light_w, colour=np.array([1.0, 0.97, 0.92]), specular=0.15)
    bg = np.broadcast_to(np.array([0.25, 0.28, 0.32], np.float32), (height, width, 3))
    posed = [(o, T_cam_world @ T) for o, T in objects]
    out = render_scene(posed, K, width, height, light, plane=plane, background=bg)
    depth = out.depth
    if noise:
        try:
            from cogpose.synth.scene import apply_depth_noise

            depth = apply_depth_noise(depth, out.normals, K, rng, strength=0.5)
        except ImportError:  # OpenCV missing: exact depth
            pass
    rgb = np.clip(out.rgb + (rng.normal(0.0, 0.01, out.rgb.shape) if noise else 0.0), 0, 1)
    return (rgb * 255.0 + 0.5).astype(np.uint8), np.asarray(depth, np.float32), out.inst


def table_objects_scene(seed: int = 0, target_present: bool = True, lookalike_scale: float = 0.6,
                        n_distractors: int = 2, width: int = 640, height: int = 480, target_size_mm: float = 170.0,
                        noise: bool = True) -> SyntheticScene:
    """A reference view of a target and a scene with the target (or not), a look-alike and distractors.

    Args:
        seed: picks the objects (procedural numbers ``1000 + 4 seed ...``), their places, turns and the cameras.
        target_present: put the target into the scene.
        lookalike_scale: size of the look-alike relative to the target (``0``: no look-alike).
        n_distractors: other objects in the scene.
        width, height: image size (fx = fy = 0.9 width, principal point at the centre).
        target_size_mm: the target's diameter (bounding-box diagonal); distractors are 120..200 mm.
        noise: sensor noise on depth and colour.
    """
    from cogpose.data.views import RGBDView
    from cogpose.demo_scene import look_at
    from cogpose.synth.procedural import procedural_object

    rng = np.random.default_rng([4049, int(seed)])
    base = 1000 + 4 * int(seed)
    target, _ = _scaled(procedural_object(base), target_size_mm, "target", 1)
    objects = []
    slots = [(-240.0, 0.0), (0.0, 0.0), (240.0, 0.0), (-120.0, 230.0), (120.0, 230.0)]
    order = rng.permutation(len(slots))
    k = 0
    placed = []
    if target_present:
        placed.append(("target", target))
    if lookalike_scale > 0:
        look, _ = _scaled(target, target_size_mm * lookalike_scale, "lookalike", 2)
        placed.append(("lookalike", look))
    for j in range(int(n_distractors)):
        d, _ = _scaled(procedural_object(base + 1 + j), float(rng.uniform(120.0, 200.0)), f"distractor{j}", 3 + j)
        placed.append((f"distractor{j}", d))
    for name, obj in placed:
        xy = slots[order[k % len(slots)]]
        k += 1
        objects.append((obj, _pose_on_table(obj, float(rng.uniform(0, 2 * np.pi)), xy)))
    f = 0.9 * width
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    centre = np.array([0.0, 90.0, 40.0])
    az, el = float(rng.uniform(-110.0, -70.0)), float(np.deg2rad(rng.uniform(40.0, 55.0)))
    dist = float(rng.uniform(850.0, 1000.0))
    pos = centre + dist * np.array([np.cos(el) * np.cos(np.deg2rad(az)), np.cos(el) * np.sin(np.deg2rad(az)), np.sin(el)])
    T_scene = look_at(pos, centre)
    rgb, depth, inst = _render(objects, T_scene, K, width, height, rng, noise)
    names = [n for n, _ in placed]
    tmask = inst == names.index("target") if target_present else np.zeros((height, width), bool)
    lmask = inst == names.index("lookalike") if lookalike_scale > 0 else np.zeros((height, width), bool)
    scene = RGBDView(rgb=rgb, depth=depth, K=K, mask=tmask, name=f"synthetic_scene_{seed}", scene_id=int(seed), im_id=0)
    # the reference: the target alone, from another side
    T_ref_obj = _pose_on_table(target, float(rng.uniform(0, 2 * np.pi)), (0.0, 0.0))
    az_r = az + float(rng.choice([-1.0, 1.0])) * float(rng.uniform(30.0, 60.0))
    el_r = float(np.deg2rad(rng.uniform(35.0, 55.0)))
    c_r = np.array([0.0, 0.0, 50.0])
    d_r = float(rng.uniform(600.0, 800.0))
    pos_r = c_r + d_r * np.array([np.cos(el_r) * np.cos(np.deg2rad(az_r)), np.cos(el_r) * np.sin(np.deg2rad(az_r)),
                                  np.sin(el_r)])
    T_ref = look_at(pos_r, c_r)
    rgb_r, depth_r, inst_r = _render([(target, T_ref_obj)], T_ref, K, width, height, rng, noise)
    reference = RGBDView(rgb=rgb_r, depth=depth_r, K=K, mask=inst_r == 0, pose=T_ref @ T_ref_obj, obj_id=1,
                         name=f"synthetic_reference_{seed}")
    return SyntheticScene(scene=scene, reference=reference, target_mask=tmask, lookalike_mask=lmask)
