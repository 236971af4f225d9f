"""One procedural object on a table seen by any number of cameras: views that share one object frame.

For trying several references (``cogpose estimate --reference R1 --reference R2 ...``) and sequences
(``cogpose track``) without data, and for their tests. Every view is an :class:`~cogpose.data.views.RGBDView`
whose ``pose`` is the GT ``T_cam_model`` (mm), so a view written with :meth:`RGBDView.to_folder` carries its
``reference_pose.json``.

* :func:`table_scene` - procedural object ``object_index`` resting on a checkered table (world z = 0 is the
  table, z up), in a fixed asymmetric orientation; camera intrinsics and image size.
* :func:`orbit_camera` - ``T_cam_world`` of a camera on a sphere around the object (azimuth, elevation,
  distance), looking at its centre.
* :func:`camera_path` - a smoothly moving camera (azimuth, elevation and distance change a little per frame).
* :func:`render_view` - ray-cast one view (synth renderer, :func:`cogpose.synth.renderer.render_scene`), with
  the synth depth-sensor model at half strength when OpenCV is installed.
* :func:`write_views` - view folders ``DIR/000000``, ``DIR/000001``, ... (the layout ``cogpose track --frames``
  reads).

Needs open3d (the ``render`` extra) like the rest of the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["TableScene", "table_scene", "orbit_camera", "camera_path", "render_view", "write_views"]


@dataclass
class TableScene:
    """A procedural object on a table. ``T_world_model [4, 4]`` (mm), ``centre [3]`` the object's bounding-box
    centre in the world, ``K [3, 3]`` and ``width`` x ``height`` the cameras' intrinsics."""

    obj: object
    T_world_model: np.ndarray
    centre: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @property
    def default_distance(self) -> float:
        """Camera distance (mm) at which the object spans about half the image height."""
        return float(self.K[1, 1] * self.obj.diameter / (0.5 * self.height))


def table_scene(object_index: int = 2, width: int = 320, height: int = 240, focal: float | None = None,
                tilt_deg: float = 50.0) -> TableScene:
    """The object ``proc_{object_index:06d}`` on a table.

    Args:
        object_index: procedural object number (:func:`cogpose.synth.procedural.procedural_object`).
        width, height: image size; focal: ``fx = fy`` in pixels (default ``0.9 * width``, about a Kinect's
            field of view); the principal point is the image centre.
        tilt_deg: the object is turned by this angle about a fixed oblique axis before it is put on the
            table, so no face of it is aligned with the camera path.
    """
    from cogpose.demo_scene import _axis_angle
    from cogpose.synth.procedural import procedural_object

    obj = procedural_object(int(object_index))
    R = _axis_angle(np.array([0.2, -0.6, 0.75]), np.deg2rad(tilt_deg))
    v = obj.vertices.astype(np.float64) @ R.T
    lo, hi = v.min(0), v.max(0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]  # centred over the origin, on z = 0
    f = 0.9 * width if focal is None else float(focal)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return TableScene(obj=obj, T_world_model=T, centre=np.array([0.0, 0.0, (hi[2] - lo[2]) / 2]), K=K,
                      width=int(width), height=int(height))


def orbit_camera(scene: TableScene, azimuth_deg: float, elevation_deg: float = 40.0,
                 distance: float | None = None) -> np.ndarray:
    """``T_cam_world [4, 4]`` of an OpenCV camera at (azimuth, elevation) around the object centre, looking at it.

    ``distance`` in mm (default :attr:`TableScene.default_distance`).
    """
    from cogpose.demo_scene import look_at

    d = scene.default_distance if distance is None else float(distance)
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    pos = scene.centre + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(pos, scene.centre)


def camera_path(scene: TableScene, n_frames: int, azimuth_deg: float = -60.0, step_deg: float = 4.0,
                elevation_deg: float = 40.0, elevation_swing_deg: float = 6.0,
                distance_swing: float = 0.08) -> list[np.ndarray]:
    """``n_frames`` cameras ``T_cam_world`` of a camera moving around the object: the azimuth advances by
    ``step_deg`` per frame while the elevation and the distance swing smoothly (by ``elevation_swing_deg`` and
    ``distance_swing`` x the default distance)."""
    out = []
    for i in range(int(n_frames)):
        phase = 2 * np.pi * i / max(int(n_frames), 2)
        out.append(orbit_camera(scene, azimuth_deg + step_deg * i, elevation_deg + elevation_swing_deg * np.sin(phase),
                                scene.default_distance * (1.0 + distance_swing * np.sin(0.5 * phase))))
    return out


def _table_colour(p_world: np.ndarray) -> np.ndarray:
    cell = (np.floor(p_world[:, 0] / 60.0) + np.floor(p_world[:, 1] / 60.0)) % 2
    return np.where(cell[:, None] > 0, [0.62, 0.55, 0.45], [0.42, 0.36, 0.30]).astype(np.float32)


def render_view(scene: TableScene, T_cam_world: np.ndarray, name: str = "view", seed: int = 0,
                noise: bool = True):
    """Ray-cast the scene from ``T_cam_world`` -> :class:`~cogpose.data.views.RGBDView` with ``pose`` the GT
    ``T_cam_model`` and ``mask`` the object's visible pixels. ``seed`` drives the sensor noise."""
    from cogpose.data.views import RGBDView
    from cogpose.synth.renderer import Light, render_scene

    rng = np.random.default_rng([7331, int(seed)])
    T_cw = np.asarray(T_cam_world, dtype=np.float64)
    T_wc = np.linalg.inv(T_cw)
    T_cm = T_cw @ scene.T_world_model
    half = 10.0 * scene.default_distance
    corners_w = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    plane = (corners_w @ T_cw[:3, :3].T + T_cw[:3, 3],
             lambda p_cam: _table_colour(p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]))
    light_w = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])
    light = Light(direction_cam=T_cw[:3, :3] @ light_w, colour=np.array([1.0, 0.97, 0.92]), specular=0.15)
    bg = np.broadcast_to(np.array([0.25, 0.28, 0.32], np.float32), (scene.height, scene.width, 3))
    out = render_scene([(scene.obj, T_cm)], scene.K, scene.width, scene.height, light, plane=plane, background=bg)
    depth = out.depth
    if noise:
        try:
            from cogpose.synth.scene import apply_depth_noise

            depth = apply_depth_noise(depth, out.normals, scene.K, rng, strength=0.5)
        except ImportError:  # OpenCV missing: noise-free depth
            pass
    rgb = np.clip(out.rgb + (rng.normal(0.0, 0.01, out.rgb.shape) if noise else 0.0), 0, 1)
    return RGBDView(rgb=(rgb * 255.0 + 0.5).astype(np.uint8), depth=np.asarray(depth, np.float32), K=scene.K.copy(),
                    mask=out.inst == 0, pose=T_cm, obj_id=scene.obj.obj_id, name=name)


def write_views(views: Sequence, folder: str | Path) -> list[Path]:
    """Write ``views`` as ``folder/000000``, ``folder/000001``, ... (:meth:`RGBDView.to_folder`)."""
    root = Path(folder)
    return [v.to_folder(root / f"{i:06d}") for i, v in enumerate(views)]
