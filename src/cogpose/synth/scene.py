"""Random scenes and sensor models for synthetic RGB-D images.

Scene layout (world frame: z up, supporting plane ``z = 0``; units mm):

* the *target* object gets a uniformly random rotation and rests on the plane (lowest vertex at ``z = 0``);
* ``0..max_distractors`` *distractors* (other library objects, also annotated) stand around it without
  overlapping footprints;
* with probability ``occluder_prob``, 1..``max_occluders`` *occluders* float between the camera and the target,
  offset sideways so they cover part of it (the paper's setting: partial, occluded views);
* the camera looks at the target from a random elevation (10..80 deg) and azimuth, with a small roll and
  look-at jitter, at the distance where the target spans ``target_frac`` of the shorter image side; intrinsics
  have a random field of view and a principal point near the centre.

There is no physics simulation (MegaPose uses BlenderProc drops); random resting orientations cover all object
viewpoints, which is what pair training needs.

Sensor models, following the Kinect/structured-light noise literature (Nguyen et al., 3DIMPVT 2012: axial
sigma ~ 1.2 mm + 1.9 mm * (z[m] - 0.4)^2; missing data at depth edges and grazing angles):

* depth: axial Gaussian noise (scaled by ``depth_noise``), a smooth low-frequency wobble, missing pixels at
  depth discontinuities (randomly dilated), at grazing angles, in random blobs and as salt dropout, range
  limits; quantisation happens when the 16-bit PNG is written;
* masks: random erosion / dilation and boundary jitter (segmentation-like errors), probability ``mask_noise``;
* colour: brightness / contrast / saturation / hue / gamma jitter, sensor noise, occasional blur.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from cogpose.synth.objects import SolidTexture, SynthObject
from cogpose.synth.procedural import random_palette, random_solid_texture
from cogpose.synth.renderer import Light

__all__ = [
    "SceneConfig",
    "Scene",
    "random_rotation_np",
    "sample_scene",
    "sample_intrinsics",
    "apply_depth_noise",
    "perturb_mask",
    "colour_jitter",
]


@dataclass
class SceneConfig:
    """Knobs of the scene sampler and the sensor models (see the module docstring)."""

    width: int = 640
    height: int = 480
    fov_deg: tuple[float, float] = (45.0, 70.0)
    elevation_deg: tuple[float, float] = (10.0, 80.0)
    roll_deg: float = 30.0
    target_frac: tuple[float, float] = (0.25, 0.6)
    max_distractors: int = 4
    occluder_prob: float = 0.5
    max_occluders: int = 2
    plane_prob: float = 0.95
    depth_noise: float = 1.0
    mask_noise: float = 0.5
    colour_jitter: float = 1.0
    #: > 0: the views of one layout follow a camera path (a hand-held capture): the azimuth advances by this
    #: many degrees per view, elevation, distance and roll drift slowly (see :func:`sample_scene`)
    camera_step_deg: float = 0.0


@dataclass
class Scene:
    """A sampled scene: intrinsics, camera pose, posed objects (camera frame), plane, light, background."""

    K: np.ndarray
    width: int
    height: int
    T_cam_world: np.ndarray
    objects: list[tuple[SynthObject, np.ndarray]] = field(default_factory=list)  # (obj, T_cam_model)
    plane: tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]] | None = None
    light: Light | None = None
    background: np.ndarray | None = None


def random_rotation_np(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation ``[3, 3]`` (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def sample_intrinsics(rng: np.random.Generator, width: int, height: int, fov_deg: tuple[float, float]) -> np.ndarray:
    """Pinhole ``K [3, 3]``: horizontal FoV uniform in ``fov_deg``, fy = fx (+-1%), principal point near the
    image centre ``((W - 1) / 2, (H - 1) / 2)`` (+-2% of the size)."""
    fov = np.deg2rad(rng.uniform(*fov_deg))
    fx = width / 2.0 / np.tan(fov / 2.0)
    fy = fx * (1.0 + rng.uniform(-0.01, 0.01))
    cx = (width - 1) / 2.0 + rng.uniform(-0.02, 0.02) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.02, 0.02) * height
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _rest_on_plane(obj: SynthObject, R: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``T_world_model`` with rotation ``R`` whose footprint centre is at ``xy`` and lowest vertex at z = 0."""
    v = obj.vertices.astype(np.float64) @ R.T
    c = 0.5 * (v.max(0) + v.min(0))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [xy[0] - c[0], xy[1] - c[1], -v[:, 2].min()]
    return T


def _footprint_radius(obj: SynthObject, R: np.ndarray) -> float:
    v = obj.vertices.astype(np.float64) @ R.T
    c = 0.5 * (v.max(0) + v.min(0))
    return float(np.linalg.norm(v[:, :2] - c[:2], axis=1).max())


def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """``T_cam_world`` of an OpenCV camera (x right, y down, z forward) at ``position`` looking at ``target``."""
    z = target - position
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R_world_cam = np.stack([x, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_world_cam.T
    T[:3, 3] = -R_world_cam.T @ position
    return T


def _low_freq_image(rng: np.random.Generator, width: int, height: int, cells: int = 4) -> np.ndarray:
    import cv2

    small = rng.random((cells, cells + 1, 3)).astype(np.float32)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _occluders(rng: np.random.Generator, pick_other: Callable[[np.random.Generator], SynthObject | None],
               conf: SceneConfig, T_cam_world: np.ndarray, pos: np.ndarray, c_t: np.ndarray, d_t: float,
               dist: float) -> list[tuple[SynthObject, np.ndarray]]:
    """Occluders placed between the camera (at ``pos``, ``dist`` from the target's centre ``c_t``) and the target
    (diameter ``d_t``), each looking 0.3-1.0x the target's size, above the table: ``[(object, T_world_object)]``."""
    out: list[tuple[SynthObject, np.ndarray]] = []
    cam_right = T_cam_world[0, :3]
    cam_down = T_cam_world[1, :3]
    for _ in range(int(rng.integers(1, conf.max_occluders + 1))):
        obj = pick_other(rng)
        if obj is None:
            break
        # distance fraction s so the occluder looks 0.3..1.0x the target's size (d_o / s ~ ratio * d_t)
        s = obj.diameter / (rng.uniform(0.3, 1.0) * d_t)
        if s > 0.85:  # much larger than the target: it would have to stand behind it
            continue
        s = max(s, 0.3)
        ang = rng.uniform(0, 2 * np.pi)
        off = rng.uniform(0.25, 0.75) * (d_t / 2 + obj.diameter / 2) * (1 - s)
        centre = pos + s * (c_t - pos) + off * (np.cos(ang) * cam_right + np.sin(ang) * cam_down)
        R = random_rotation_np(rng)
        v = obj.vertices.astype(np.float64) @ R.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - 0.5 * (v.max(0) + v.min(0))
        vw = v + T[:3, 3]
        if vw[:, 2].min() < 0:  # keep it above the table
            T[2, 3] -= vw[:, 2].min()
            vw[:, 2] -= vw[:, 2].min()
        z_cam = vw @ T_cam_world[2, :3] + T_cam_world[2, 3]
        if z_cam.min() < max(0.15 * dist, 50.0):
            continue
        out.append((obj, T))
    return out


def sample_scene(
    rng: np.random.Generator,
    target: SynthObject,
    pick_other: Callable[[np.random.Generator], SynthObject | None],
    conf: SceneConfig,
    layout_rng: np.random.Generator | None = None,
    view_index: int = 0,
) -> Scene:
    """Sample a scene around ``target``; ``pick_other(rng)`` returns a distractor / occluder object (or None).

    ``Scene.objects[0]`` is the target. ``layout_rng`` (default: ``rng``) draws what stays fixed when one
    layout is seen from several cameras: the target's resting pose, the distractors and the table texture;
    ``rng`` draws the camera, the occluders between camera and target, the light and the background. Several
    calls with the same ``layout_rng`` seed and different ``rng`` seeds give views of one static scene from
    independent viewpoints, whose relative rotations spread over 0-180 deg (pairs of independently posed
    objects are uniform on SO(3): only 0.75 % of them lie under 30 deg).
    """
    lr = rng if layout_rng is None else layout_rng
    W, H = conf.width, conf.height
    K = sample_intrinsics(rng, W, H, conf.fov_deg)
    d_t = target.diameter
    R_t = random_rotation_np(lr)
    placed: list[tuple[SynthObject, np.ndarray]] = [(target, _rest_on_plane(target, R_t, np.zeros(2)))]
    circles = [(np.zeros(2), _footprint_radius(target, R_t))]
    for _ in range(int(lr.integers(0, conf.max_distractors + 1))):
        obj = pick_other(lr)
        if obj is None:
            break
        R = random_rotation_np(lr)
        r = _footprint_radius(obj, R)
        for _try in range(8):
            ang = lr.uniform(0, 2 * np.pi)
            dist = circles[0][1] + r + lr.uniform(0.05, 1.2) * d_t
            xy = dist * np.array([np.cos(ang), np.sin(ang)])
            if all(np.linalg.norm(xy - c) > r + rc for c, rc in circles):
                placed.append((obj, _rest_on_plane(obj, R, xy)))
                circles.append((xy, r))
                break
    # camera
    v_t = target.vertices.astype(np.float64) @ placed[0][1][:3, :3].T + placed[0][1][:3, 3]
    c_t = 0.5 * (v_t.max(0) + v_t.min(0))
    if conf.camera_step_deg > 0 and layout_rng is not None:
        # a camera path: the start is part of the layout (drawn after everything else of it, so layouts of
        # generations without a path are unchanged); views differ by their index along the path
        frac0 = lr.uniform(*conf.target_frac)
        lo, hi = conf.elevation_deg
        elev0 = lr.uniform(lo + 8.0, hi - 8.0) if hi - lo > 16.0 else 0.5 * (lo + hi)
        azim0, roll0, phase = lr.uniform(0, 360.0), lr.uniform(-0.5, 0.5) * conf.roll_deg, lr.uniform(0, 2 * np.pi)
        k = float(view_index)
        frac = frac0 * (1.0 + 0.1 * np.sin(0.3 * k + phase))
        elev = np.deg2rad(elev0 + 8.0 * np.sin(0.2 * k + phase) + rng.uniform(-1.0, 1.0))
        azim = np.deg2rad(azim0 + conf.camera_step_deg * k + rng.uniform(-1.0, 1.0))
        roll = np.deg2rad(roll0 + rng.uniform(-2.0, 2.0))
        dist = K[0, 0] * d_t / (frac * min(W, H))
    else:
        frac = rng.uniform(*conf.target_frac)
        dist = K[0, 0] * d_t / (frac * min(W, H))
        elev = np.deg2rad(rng.uniform(*conf.elevation_deg))
        azim = rng.uniform(0, 2 * np.pi)
        roll = None
    pos = c_t + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    look = c_t + rng.uniform(-0.2, 0.2, 3) * d_t
    if roll is None:
        roll = np.deg2rad(rng.uniform(-conf.roll_deg, conf.roll_deg))
    T_cam_world = _look_at(pos, look, roll)
    # occluders between camera and target
    if rng.random() < conf.occluder_prob:
        placed += _occluders(rng, pick_other, conf, T_cam_world, pos, c_t, d_t, dist)
    scene = Scene(K=K, width=W, height=H, T_cam_world=T_cam_world)
    scene.objects = [(o, T_cam_world @ T) for o, T in placed]
    # supporting plane with a procedural texture in world coordinates
    if lr.random() < conf.plane_prob:
        half = max(6.0 * dist, 10.0 * d_t)
        corners_w = np.array([[-half, -half, 0, 1], [half, -half, 0, 1], [half, half, 0, 1], [-half, half, 0, 1]], float)
        corners_w[:, :2] += c_t[:2]
        corners_c = (T_cam_world @ corners_w.T).T[:, :3]
        tex = random_solid_texture(lr, float(lr.uniform(1.0, 4.0) * d_t))
        T_world_cam = np.linalg.inv(T_cam_world)

        def plane_colour(p_cam: np.ndarray, tex: SolidTexture = tex, T=T_world_cam) -> np.ndarray:
            return tex.evaluate(p_cam @ T[:3, :3].T + T[:3, 3])

        scene.plane = (corners_c, plane_colour)
    # light from the upper hemisphere
    le = np.deg2rad(rng.uniform(20, 90))
    la = rng.uniform(0, 2 * np.pi)
    L_world = np.array([np.cos(le) * np.cos(la), np.cos(le) * np.sin(la), np.sin(le)])
    scene.light = Light(
        direction_cam=T_cam_world[:3, :3] @ L_world,
        colour=np.clip(1.0 + rng.uniform(-0.15, 0.15, 3), 0, 1.2),
        ambient=float(rng.uniform(0.2, 0.5)),
        diffuse=float(rng.uniform(0.5, 0.9)),
        specular=float(rng.uniform(0.0, 0.4)),
        shininess=float(rng.uniform(10, 80)),
        shadows=bool(rng.random() < 0.8),
    )
    scene.background = _low_freq_image(rng, W, H) * random_palette(rng, 1)[0].astype(np.float32)
    return scene


# --------------------------------------------------------------------------------------------- sensor models
def apply_depth_noise(
    depth: np.ndarray, normals: np.ndarray, K: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
    min_range: float = 100.0, max_range: float = 6000.0,
) -> np.ndarray:
    """Real-sensor-like depth ``[H, W]`` float32 mm (0 = missing) from a perfect render.

    ``normals [H, W, 3]`` are camera-frame unit normals and ``K [3, 3]`` the intrinsics (for grazing-angle
    dropout). ``strength = 0`` only
    applies the range limits.
    """
    import cv2

    d = depth.astype(np.float64).copy()
    H, W = d.shape
    valid = d > 0
    if strength > 0 and valid.any():
        zm = d / 1000.0
        sigma = strength * rng.uniform(0.5, 1.5) * (1.2 + 1.9 * (zm - 0.4) ** 2)
        d = d + rng.standard_normal(d.shape) * sigma
        wob = cv2.resize(rng.standard_normal((6, 8)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
        d = d + wob * strength * rng.uniform(0.0, 1.5)
        drop = np.zeros_like(valid)
        # depth discontinuities
        dz = np.zeros_like(d)
        for ax in (0, 1):
            g = np.abs(np.diff(np.where(valid, depth, 0.0), axis=ax))
            if ax == 0:
                dz[1:] = np.maximum(dz[1:], g)
                dz[:-1] = np.maximum(dz[:-1], g)
            else:
                dz[:, 1:] = np.maximum(dz[:, 1:], g)
                dz[:, :-1] = np.maximum(dz[:, :-1], g)
        edges = (dz > np.maximum(15.0, 0.03 * depth)).astype(np.uint8)
        r = int(rng.integers(0, 3))
        if r:
            edges = cv2.dilate(edges, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        drop |= (edges > 0) & (rng.random(d.shape) < rng.uniform(0.3, 0.9) * min(strength, 1.0))
        # grazing angles: |cos| between the normal and the viewing ray
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        cos = np.abs((normals * ray).sum(-1))
        drop |= valid & (cos < rng.uniform(0.05, 0.2) * min(strength, 1.0))
        # blobs and salt
        blob = cv2.resize(rng.random((H // 16 + 1, W // 16 + 1)).astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        drop |= blob > 1.0 - rng.uniform(0.0, 0.04) * min(strength, 1.0)
        drop |= rng.random(d.shape) < rng.uniform(0.0, 0.01) * min(strength, 1.0)
        d[drop] = 0.0
    d[~valid] = 0.0
    d[(d < min_range) | (d > max_range)] = 0.0
    return d.astype(np.float32)


def perturb_mask(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Segmentation-like errors on a bool mask ``[H, W]``: erosion or dilation by 1..3 px and a jittered
    boundary (blurred mask + low-frequency noise, re-thresholded). Never returns an empty mask for a non-empty
    input (falls back to the input)."""
    import cv2

    if mask.sum() < 50:
        return mask.copy()
    m = mask.astype(np.uint8)
    H, W = m.shape
    r = int(rng.integers(1, 4))
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    op = rng.integers(3)
    if op == 0:
        m = cv2.erode(m, k)
    elif op == 1:
        m = cv2.dilate(m, k)
    f = cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigmaX=float(rng.uniform(1.0, 3.0)))
    noise = cv2.resize(rng.standard_normal((H // 24 + 2, W // 24 + 2)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    out = f + 0.15 * noise > 0.5
    return out if out.any() else mask.copy()


def colour_jitter(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Photometric jitter of a float image ``[H, W, 3]`` (0..1) -> uint8 ``[H, W, 3]``."""
    import cv2

    x = rgb.astype(np.float32)
    if strength > 0:
        s = strength
        x = x * rng.uniform(1 - 0.3 * s, 1 + 0.3 * s)  # brightness
        m = x.mean()
        x = (x - m) * rng.uniform(1 - 0.3 * s, 1 + 0.3 * s) + m  # contrast
        g = x.mean(axis=2, keepdims=True)
        x = g + (x - g) * rng.uniform(1 - 0.4 * s, 1 + 0.3 * s)  # saturation
        # hue: rotate chroma around the grey axis
        a = rng.uniform(-0.1, 0.1) * s * np.pi
        axis = np.ones(3) / np.sqrt(3)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        Rh = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx
        x = x @ Rh.T.astype(np.float32)
        x = np.clip(x, 0, 1) ** rng.uniform(1 - 0.2 * s, 1 + 0.2 * s)  # gamma
        x = x * (1 + rng.uniform(-0.05, 0.05, 3).astype(np.float32) * s)  # white balance
        x = x + rng.standard_normal(x.shape).astype(np.float32) * rng.uniform(0.0, 0.02) * s
        if rng.random() < 0.2 * s:
            x = cv2.GaussianBlur(x, (0, 0), sigmaX=float(rng.uniform(0.4, 1.0)))
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def visible_masks(inst: np.ndarray, n: int) -> list[np.ndarray]:
    """Exact visible masks ``[H, W]`` bool of objects ``0..n-1`` from a render's instance map."""
    return [inst == i for i in range(n)]


def choose(rng: np.random.Generator, items: Sequence):
    return items[int(rng.integers(len(items)))]
