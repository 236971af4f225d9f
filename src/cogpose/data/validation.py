"""Checks of the small numeric inputs every reader shares: pinhole intrinsics and rigid poses (numpy only).

The view, camera and pose-file readers all use these, so they live below them (no import circle).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError

__all__ = ["check_intrinsics", "check_pose", "parse_pose", "load_pose_file", "check_view"]


def check_view(view: Any, default_name: str) -> None:
    """Raise :class:`InputError` unless ``view`` is an :class:`~cogpose.data.views.RGBDView`-like object whose
    ``validate()`` passes (errors name the view, or ``default_name`` when it has no name)."""
    name = getattr(view, "name", "") or default_name
    if not all(hasattr(view, attr) for attr in ("rgb", "depth", "K", "mask")):
        raise InputError(f"{name}: expected an RGBDView, got {type(view).__name__}")
    if hasattr(view, "validate"):
        view.validate()


def check_intrinsics(K: Any, name: str = "K") -> np.ndarray:
    """Return ``K`` as ``float64 [3, 3]`` or raise :class:`InputError` naming ``name``.

    K must be finite with fx, fy > 0, a positive principal point and last row ``[0, 0, 1]``.
    """
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: intrinsics are not numbers ({exc})") from exc
    if K.size != 9:
        raise InputError(f"{name}: intrinsics need 9 numbers (3x3), got {K.size}")
    K = K.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name}: intrinsics contain NaN or inf: {K.reshape(-1).tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise InputError(f"{name}: focal lengths must be positive, got fx={fx}, fy={fy}")
    if cx <= 0 or cy <= 0:
        raise InputError(f"{name}: principal point must be positive, got cx={cx}, cy={cy}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise InputError(f"{name}: not a pinhole intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {K.tolist()}")
    return K


def check_pose(pose: Any, name: str) -> np.ndarray:
    """Return a rigid transform ``pose`` as ``float64 [4, 4]`` or raise :class:`InputError` naming ``name``.

    The rotation must be orthonormal within 3e-2 (LM-O's official GT deviates by up to ~1e-2) with det > 0.
    """
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: pose is not numeric ({exc})") from exc
    if T.shape != (4, 4):
        raise InputError(f"{name}: pose must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: pose contains NaN or inf")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"{name}: last row of the pose must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 3e-2 or np.linalg.det(R) < 0:
        raise InputError(f"{name}: rotation part of the pose is not a rotation matrix")
    return T


def parse_pose(obj: Any, name: str = "pose") -> np.ndarray:
    """A 4x4 rigid transform (mm) from one of the JSON forms cogpose accepts -> ``float64 [4, 4]``.

    Accepted: a 4x4 nested list or 16 numbers (row-major); ``{"T_cam_model": 4x4}`` (the view folder's
    ``reference_pose.json``); ``{"T": 4x4}``, ``{"matrix": 4x4}``; ``{"R": 3x3 | 9, "t": 3}``; BOP
    ``{"cam_R_m2c": 9, "cam_t_m2c": 3}``. The rotation must be orthonormal within 3e-2 (LM-O's GT is off by ~1e-2).
    """
    if isinstance(obj, dict):
        for key in ("T_cam_model", "T", "matrix", "T_q_model"):
            if key in obj:
                return parse_pose(obj[key], f"{name}: {key}")
        for rk, tk in (("R", "t"), ("cam_R_m2c", "cam_t_m2c")):
            if rk in obj and tk in obj:
                try:
                    R = np.asarray(obj[rk], dtype=np.float64).reshape(3, 3)
                    t = np.asarray(obj[tk], dtype=np.float64).reshape(3)
                except (TypeError, ValueError) as exc:
                    raise InputError(f"{name}: {rk}/{tk} must be 3x3 (or 9) and 3 numbers ({exc})") from exc
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, t
                return parse_pose(T.tolist(), name)
        raise InputError(f"{name}: expected T_cam_model (4x4), R + t, or cam_R_m2c + cam_t_m2c; got keys {sorted(obj)}")
    try:
        T = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: pose is not numeric ({exc})") from exc
    if T.size == 16:
        T = T.reshape(4, 4)
    return check_pose(T, name)


def load_pose_file(path: str | Path) -> np.ndarray:
    """Read a pose JSON (forms of :func:`parse_pose`) -> ``float64 [4, 4]``; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            obj = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: invalid JSON ({exc})") from exc
    return parse_pose(obj, str(path))
