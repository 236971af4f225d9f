"""The embedded demo pair: a real scanned, textured object shipped in the package, seen by two cameras.

Nothing is downloaded. The default object is the YCB 072-a toy airplane scan in ``cogpose/assets/demo_object/``
(``model.obj`` / ``model.mtl`` / ``texture.png``, 8000 faces, about 26 cm across, no rotational symmetry;
CC-BY-4.0, see ``ATTRIBUTION.md`` there). It is one of the meshes held out from the shipped checkpoint's
training set (the validation split of :func:`cogpose.synth.objects.split_of`). ``which="procedural"`` gives the
earlier demo object instead, :func:`cogpose.synth.procedural.procedural_object` number :data:`DEMO_OBJECT` (a
composite shape with a smooth-noise solid texture, about 16 cm across).

The object rests on a textured table and is rendered by the synth package's CPU ray caster
(:func:`cogpose.synth.renderer.render_scene`) at 640 x 480 with Kinect-like intrinsics (fx = fy = 575,
principal point near the centre). The reference camera looks at the object from 45 deg elevation; the query
camera is the reference camera rig rotated about the object's centre by :data:`ROTATION_RANGE_DEG` (60..75 deg,
axis near the vertical, random with ``seed``, kept where the query camera stays 20..70 deg above the table) and
moved up to 8 % closer or further, so the true relative pose ``T_q_r`` is a wide rotation plus a translation.
Depth gets the synth package's sensor model at half strength (noise, missing pixels at edges) when OpenCV is
installed, and Gaussian axial noise otherwise.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "DEMO_OBJECT", "DEMO_K", "DEMO_MESH_DIR", "OBJECTS", "DEFAULT_OBJECT", "ROTATION_RANGE_DEG", "DemoPair",
    "load_demo_object", "make_demo_pair", "look_at",
]

#: procedural object index of the ``object="procedural"`` demo object.
DEMO_OBJECT = 2
#: the shipped scan: model.obj / model.mtl / texture.png, object.json (name, licence, attribution), ATTRIBUTION.md
DEMO_MESH_DIR = Path(__file__).resolve().parent / "assets" / "demo_object"
#: choices of ``make_demo_pair(which=...)`` / ``cogpose demo --object``
OBJECTS = ("airplane", "procedural")
DEFAULT_OBJECT = "airplane"
#: range of the true relative rotation (deg) between the reference and the query camera
ROTATION_RANGE_DEG = (60.0, 75.0)
#: demo intrinsics (640 x 480).
DEMO_K = np.array([[575.0, 0.0, 319.5], [0.0, 575.0, 239.5], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 640, 480


@dataclass
class DemoPair:
    """Query / reference :class:`~cogpose.data.views.RGBDView` with the true ``T_q_r`` (reference -> query, mm).

    ``rotation_deg`` is the angle of the true relative rotation; ``licence`` / ``attribution`` describe the object
    and ``held_out`` says whether the shipped checkpoint saw it (empty for the procedural one, made by code).
    """

    query: object
    reference: object
    T_q_r: np.ndarray
    rotation_deg: float
    object_name: str
    licence: str = ""
    attribution: str = ""
    held_out: str = ""


def look_at(position: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_cam_world [4, 4]`` of an OpenCV camera (x right, y down, z forward) at ``position`` looking at ``target``."""
    z = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_wc = np.stack([x, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ np.asarray(position, np.float64)
    return T


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _depth_noise(depth: np.ndarray, normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    try:
        from cogpose.synth.scene import apply_depth_noise

        return apply_depth_noise(depth, normals, DEMO_K, rng, strength=0.5)
    except ImportError:  # OpenCV missing: axial noise only (Nguyen et al. 2012 model)
        z = depth.astype(np.float64) / 1000.0
        noisy = depth + 0.5 * (1.2 + 1.9 * (z - 0.4) ** 2) * rng.standard_normal(depth.shape)
        return np.where(depth > 0, noisy, 0.0).astype(np.float32)


def load_demo_object(mesh_dir: str | Path = DEMO_MESH_DIR):
    """The shipped demo scan as a :class:`~cogpose.synth.objects.SynthObject` (mm) and its ``object.json`` dict."""
    from cogpose.errors import InputError, require
    from cogpose.synth.objects import MeshEntry, load_mesh_entry

    require("trimesh", "data")  # the OBJ reader: a clear install hint instead of a traceback
    mesh_dir = Path(mesh_dir)
    try:
        meta = json.loads((mesh_dir / "object.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"demo object: cannot read {mesh_dir / 'object.json'} ({exc}); "
                         "is the package complete?") from exc
    obj = load_mesh_entry(MeshEntry(str(meta["name"]), mesh_dir / "model.obj"), obj_id=1, units=str(meta["units"]))
    if obj.colour_kind != "texture":
        raise InputError(f"demo object: {mesh_dir / 'model.obj'} loaded without its texture (texture.png missing?)")
    return obj, meta


def _orbit(rng: np.random.Generator) -> np.ndarray:
    """Rotation (world frame) of the query rig about the object centre: 60..75 deg about a near-vertical axis."""
    angle = np.deg2rad(rng.uniform(*ROTATION_RANGE_DEG))
    axis = np.array([0.0, 0.0, 1.0]) + 0.5 * np.append(rng.standard_normal(2), 0.0)
    return _axis_angle(axis, angle)


def make_demo_pair(seed: int = 0, which: str = DEFAULT_OBJECT, noise: bool = True) -> DemoPair:
    """Render the demo query / reference pair (deterministic for a given ``seed``; ~1-2 s on a CPU).

    Args:
        seed: picks the relative rotation (axis, 60..75 deg), the distance change and the sensor noise.
        which: ``"airplane"`` (default: the shipped YCB scan) or ``"procedural"`` (procedural object
            :data:`DEMO_OBJECT`).
        noise: apply the depth sensor model.

    Returns:
        :class:`DemoPair` whose views carry their GT model -> camera poses (``view.pose``).
    """
    from cogpose.data.views import RGBDView
    from cogpose.errors import InputError
    from cogpose.synth.renderer import Light, render_scene

    rng = np.random.default_rng([20260, int(seed)])
    if which == "airplane":
        obj, meta = load_demo_object()
        # the scan frame has z up and the object standing on its wheels: keep it upright
        R_w_m = _axis_angle(np.array([0.0, 0.0, 1.0]), np.deg2rad(20.0))
        licence, attribution, held_out = (str(meta.get(k, "")) for k in ("licence", "attribution", "held_out"))
    elif which == "procedural":
        from cogpose.synth.procedural import procedural_object

        obj = procedural_object(DEMO_OBJECT)
        # resting on the table z = 0 in a fixed, asymmetric orientation
        R_w_m = _axis_angle(np.array([0.3, -0.5, 0.8]), 0.9)
        licence = attribution = held_out = ""
    else:
        raise InputError(f"demo object: expected one of {', '.join(OBJECTS)}, got {which!r}")
    v = obj.vertices.astype(np.float64) @ R_w_m.T
    c = 0.5 * (v.max(0) + v.min(0))
    T_w_m = np.eye(4)
    T_w_m[:3, :3] = R_w_m
    T_w_m[:3, 3] = [-c[0], -c[1], -v[:, 2].min()]
    centre = np.array([0.0, 0.0, c[2] - v[:, 2].min()])
    # reference camera: 45 deg elevation, at the distance where the object spans ~55 % of the image height
    dist = DEMO_K[0, 0] * obj.diameter / (0.55 * HEIGHT)
    elev, azim = np.deg2rad(45.0), np.deg2rad(-60.0)
    pos_r = centre + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    T_r_w = look_at(pos_r, centre)
    # query camera: rotate the whole reference camera (position and orientation) about the object centre, then
    # move it along its viewing direction: the relative rotation is exactly the orbit angle. An orbit that would
    # take the camera below 20 deg or above 70 deg elevation is drawn again (deterministic for a seed).
    T_w_r = np.linalg.inv(T_r_w)
    for _ in range(100):
        R_orbit = _orbit(rng)
        p = R_orbit @ (T_w_r[:3, 3] - centre)
        if 20.0 <= np.degrees(np.arcsin(p[2] / np.linalg.norm(p))) <= 70.0:
            break
    T_w_q = np.eye(4)
    T_w_q[:3, :3] = R_orbit @ T_w_r[:3, :3]
    T_w_q[:3, 3] = centre + p
    T_w_q[:3, 3] += T_w_q[:3, 2] * dist * rng.uniform(-0.08, 0.08)
    T_q_w = np.linalg.inv(T_w_q)
    light_w = np.array([0.4, -0.3, 0.87])
    light_w /= np.linalg.norm(light_w)
    half = 8.0 * dist
    table = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])

    def table_colour(p_w: np.ndarray) -> np.ndarray:
        # soft wood-like stripes plus a checker, in world coordinates (mm)
        s = 0.5 + 0.5 * np.sin(p_w[:, 0] / 9.0 + 0.4 * np.sin(p_w[:, 1] / 37.0))
        chk = ((np.floor(p_w[:, 0] / 80.0) + np.floor(p_w[:, 1] / 80.0)) % 2)[:, None]
        base = np.array([0.55, 0.42, 0.30]) * (0.8 + 0.2 * s[:, None])
        return np.clip(base * (0.85 + 0.15 * chk), 0, 1).astype(np.float32)

    views = []
    for name, T_c_w in (("demo_reference", T_r_w), ("demo_query", T_q_w)):
        T_c_m = T_c_w @ T_w_m
        T_w_c = np.linalg.inv(T_c_w)
        corners_c = table @ T_c_w[:3, :3].T + T_c_w[:3, 3]

        def colour_fn(p_cam: np.ndarray, T=T_w_c) -> np.ndarray:
            return table_colour(p_cam @ T[:3, :3].T + T[:3, 3])

        light = Light(direction_cam=T_c_w[:3, :3] @ light_w, colour=np.array([1.0, 0.97, 0.92]), ambient=0.35,
                      diffuse=0.75, specular=0.15, shininess=30.0, shadows=True)
        bg = np.broadcast_to(np.array([0.25, 0.28, 0.32], np.float32), (HEIGHT, WIDTH, 3))
        out = render_scene([(obj, T_c_m)], DEMO_K, WIDTH, HEIGHT, light, plane=(corners_c, colour_fn), background=bg)
        depth = _depth_noise(out.depth, out.normals, rng) if noise else out.depth
        rgb = np.clip(out.rgb + rng.normal(0.0, 0.01, out.rgb.shape) * noise, 0, 1)
        views.append(
            RGBDView(
                rgb=(rgb * 255.0 + 0.5).astype(np.uint8),
                depth=depth.astype(np.float32),
                K=DEMO_K.copy(),
                mask=out.inst == 0,
                pose=T_c_m,
                obj_id=obj.obj_id,
                name=name,
            )
        )
    reference, query = views
    from cogpose.geometry.transforms import rotation_angle_deg

    T_q_r = query.pose @ np.linalg.inv(reference.pose)
    return DemoPair(query=query, reference=reference, T_q_r=T_q_r,
                    rotation_deg=float(rotation_angle_deg(T_q_r[:3, :3])), object_name=obj.name, licence=licence,
                    attribution=attribution, held_out=held_out)
