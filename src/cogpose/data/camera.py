"""Camera intrinsics files: cogpose/BOP ``camera.json``, ROS ``CameraInfo`` YAML, OpenCV calibration YAML/JSON.

:func:`read_camera_file` reads any of them into a :class:`CameraFile` (``K``, ``depth_scale``, image size);
:func:`find_camera_file` picks the one a view folder holds (:data:`CAMERA_FILES`, first match wins).

Accepted contents (the format is told by the keys, not the file name):

* **cogpose / BOP camera.json**: ``{"cam_K": [9 numbers, row-major], "depth_scale": s}`` (what
  :meth:`RGBDView.to_folder` writes, BOP ``scene_camera.json`` entries) or the BOP dataset form
  ``{"fx", "fy", "cx", "cy", "depth_scale", ["width", "height"]}``. ``depth_scale`` is required.
* **ROS CameraInfo YAML**: as written by ``camera_calibration`` (``image_width``, ``image_height``,
  ``camera_matrix: {rows: 3, cols: 3, data: [9]}``) or a ``sensor_msgs/CameraInfo`` message as printed by
  ``rostopic echo`` / ``ros2 topic echo`` (``width``, ``height``, ``K: [9]`` or ROS 2 ``k: [9]``).
* **OpenCV calibration YAML/JSON**: ``K`` or ``camera_matrix`` (also ``cameraMatrix``) as a 3x3 nested list, a flat
  list of 9, or an OpenCV ``FileStorage`` matrix (``!!opencv-matrix`` with ``rows, cols, dt, data`` in YAML,
  ``{"type_id": "opencv-matrix", ...}`` in JSON). The ``%YAML:1.0`` / ``%YAML 1.2`` header ``cv2.FileStorage``
  writes (PyYAML rejects the first) is skipped. ``image_width`` / ``image_height`` (or ``width`` / ``height``)
  when present.

ROS and OpenCV files carry no depth unit: ``depth_scale`` (mm per depth PNG unit) is taken from a
``depth_scale`` key when the file has one and is 1.0 otherwise (ROS ``16UC1`` depth images are millimetres).
Distortion coefficients are ignored: cogpose expects rectified images, which RGB-D drivers publish.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError, require

__all__ = ["CAMERA_FILES", "ACCEPTED_FORMATS", "CameraFile", "read_camera_file", "find_camera_file", "folder_camera"]

#: file names a view folder may hold its intrinsics in, in the order they are looked for.
CAMERA_FILES = ("camera.json", "camera_info.yaml", "camera_info.yml", "calibration.yaml", "calibration.yml",
                "calibration.json")

#: one-line description of the accepted formats, used in error messages.
ACCEPTED_FORMATS = (
    "accepted camera files: camera.json ({\"cam_K\": [9], \"depth_scale\": s} or BOP {fx, fy, cx, cy, depth_scale}), "
    "ROS CameraInfo YAML (camera_matrix: {rows, cols, data} or K: [9], with image_width/height or width/height), "
    "OpenCV calibration YAML/JSON (K or camera_matrix as a 3x3 list or an opencv-matrix {rows, cols, data})"
)

#: ROS / OpenCV files hold no depth unit: ROS 16UC1 depth images are in millimetres.
DEFAULT_DEPTH_SCALE = 1.0


@dataclass(frozen=True)
class CameraFile:
    """Intrinsics read from a file.

    Attributes:
        K: ``float64 [3, 3]`` pinhole intrinsics (checked by :func:`~cogpose.data.validation.check_intrinsics`).
        depth_scale: mm per depth PNG unit.
        width, height: image size the file states, or ``None``.
        format: ``"camera.json"``, ``"BOP camera.json"``, ``"ROS CameraInfo"`` or ``"OpenCV calibration"``.
        path: the file.
    """

    K: np.ndarray
    depth_scale: float
    width: int | None
    height: int | None
    format: str
    path: Path

    def check_size(self, shape: tuple[int, int], what: str) -> None:
        """Raise :class:`InputError` when the stated image size differs from ``shape (H, W)`` of ``what``."""
        if self.width is None or self.height is None:
            return
        if (self.height, self.width) != tuple(shape):
            raise InputError(f"{self.path}: intrinsics are for a {self.width}x{self.height} image but {what} is "
                             f"{shape[1]}x{shape[0]}")


def _fail(path: Path, problem: str) -> InputError:
    return InputError(f"{path}: {problem}; {ACCEPTED_FORMATS}")


def _opencv_yaml_loader(yaml: Any) -> type:
    """A SafeLoader that reads ``!!opencv-matrix`` (and ``!!opencv-nd-matrix``) nodes as plain mappings."""

    class Loader(yaml.SafeLoader):
        pass

    for tag in ("tag:yaml.org,2002:opencv-matrix", "tag:yaml.org,2002:opencv-nd-matrix"):
        Loader.add_constructor(tag, lambda loader, node: loader.construct_mapping(node, deep=True))
    return Loader


def _load(path: Path) -> dict:
    """The file's top-level mapping (JSON by suffix ``.json``, YAML otherwise)."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(path, f"cannot read the file ({exc})") from exc
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise _fail(path, f"invalid JSON ({exc})") from exc
    else:
        yaml = require("yaml", "data")
        # cv2.FileStorage writes a "%YAML:1.0" (OpenCV < 5) or "%YAML 1.2" directive; PyYAML rejects the first and
        # reads YAML 1.1 only: drop the directive (and only it)
        text = re.sub(r"\A\s*%YAML[:\s][^\n]*\n", "", text)
        try:
            docs = [d for d in yaml.load_all(text, Loader=_opencv_yaml_loader(yaml)) if d is not None]
        except yaml.YAMLError as exc:
            raise _fail(path, f"invalid YAML ({str(exc).splitlines()[0]})") from exc
        doc = docs[0] if docs else None
    if not isinstance(doc, dict):
        raise _fail(path, "expected a mapping of keys to values")
    return doc


def _matrix(value: Any, path: Path, key: str) -> np.ndarray:
    """A 3x3 matrix from a nested list, a flat list of 9 or a ``{rows, cols, data}`` mapping."""
    if isinstance(value, dict):
        if "data" not in value:
            raise _fail(path, f"{key} is a mapping without 'data'")
        rows, cols = value.get("rows", 3), value.get("cols", 3)
        if (rows, cols) != (3, 3):
            raise _fail(path, f"{key} is {rows}x{cols}; the camera matrix is 3x3")
        value = value["data"]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _fail(path, f"{key} holds something else than numbers ({exc})") from exc
    if arr.size != 9:
        raise _fail(path, f"{key} needs 9 numbers (3x3), got {arr.size}")
    return arr.reshape(3, 3)


def _number(doc: dict, keys: tuple[str, ...], path: Path, kind: type = float) -> Any:
    for k in keys:
        if k in doc and doc[k] is not None:
            try:
                v = kind(doc[k])
            except (TypeError, ValueError) as exc:
                raise _fail(path, f"{k} is not a number: {doc[k]!r}") from exc
            return v
    return None


def _depth_scale(doc: dict, path: Path, required: bool) -> float:
    s = _number(doc, ("depth_scale",), path)
    if s is None:
        if required:
            raise InputError(f"{path}: depth_scale missing (depth_mm = depth.png value * depth_scale)")
        return DEFAULT_DEPTH_SCALE
    if not math.isfinite(s) or s <= 0:
        raise InputError(f"{path}: depth_scale must be a positive finite number, got {s}")
    return s


def read_camera_file(path: str | Path) -> CameraFile:
    """Read intrinsics from any accepted file (module docstring); raises :class:`InputError` naming the file."""
    from cogpose.data.validation import check_intrinsics

    path = Path(path)
    doc = _load(path)
    if "cam_K" in doc:
        fmt, K, required = "camera.json", doc["cam_K"], True
        where = f"{path}: cam_K"
    elif all(k in doc for k in ("fx", "fy", "cx", "cy")):
        fmt, required = "BOP camera.json", True
        f = [_number(doc, (k,), path) for k in ("fx", "fy", "cx", "cy")]
        K = [[f[0], 0.0, f[2]], [0.0, f[1], f[3]], [0.0, 0.0, 1.0]]
        where = f"{path}: fx, fy, cx, cy"
    else:
        key = next((k for k in ("camera_matrix", "K", "k", "cameraMatrix") if k in doc), None)
        if key is None:
            raise _fail(path, f"no intrinsics found (keys: {', '.join(map(str, list(doc)[:12]))})")
        # the label only: ROS files name their distortion model / camera / projection, OpenCV ones do not
        ros_keys = ("camera_name", "distortion_model", "header", "D", "d", "P", "p", "projection_matrix")
        fmt = "ROS CameraInfo" if any(k in doc for k in ros_keys) else "OpenCV calibration"
        K, required, where = _matrix(doc[key], path, key), False, f"{path}: {key}"
    K = check_intrinsics(K, where)
    width = _number(doc, ("image_width", "width"), path, int)
    height = _number(doc, ("image_height", "height"), path, int)
    if (width is not None and width <= 0) or (height is not None and height <= 0):
        raise _fail(path, f"image size must be positive, got {width}x{height}")
    if not width or not height:
        width = height = None
    return CameraFile(K=K, depth_scale=_depth_scale(doc, path, required), width=width, height=height,
                      format=fmt, path=path)


def find_camera_file(folder: str | Path) -> Path | None:
    """The first of :data:`CAMERA_FILES` present in ``folder``, or ``None``."""
    folder = Path(folder)
    return next((folder / n for n in CAMERA_FILES if (folder / n).is_file()), None)


def folder_camera(folder: str | Path, camera: str | Path | None = None) -> CameraFile:
    """The camera of a view folder: the file ``camera`` if given, else the first of :data:`CAMERA_FILES` in
    ``folder`` (:class:`~cogpose.errors.InputError` naming them when there is none)."""
    folder = Path(folder)
    cam_path = Path(camera) if camera is not None else find_camera_file(folder)
    if cam_path is None:
        raise InputError(f"{folder / 'camera.json'}: file not found (nor {', '.join(CAMERA_FILES[1:])})")
    return read_camera_file(cam_path)
