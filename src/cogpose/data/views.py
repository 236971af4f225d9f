"""One object instance in one RGB-D image: :class:`RGBDView`.

Folder layout (the one SAM-6D's example data uses; read by :meth:`RGBDView.from_folder`, written by
:meth:`RGBDView.to_folder`)::

    DIR/rgb.png               colour image, 8-bit RGB (gray or RGBA are converted); rgb.jpg is accepted too
    DIR/depth.png             16-bit single-channel PNG, depth_mm = value * depth_scale, 0 = no measurement
    DIR/mask.png              object mask, any non-zero pixel is object (8-bit 0/255 when written)
    DIR/camera.json           {"cam_K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "depth_scale": s}; or instead a ROS
                              camera_info.yaml or OpenCV calibration.yaml/.json (cogpose.data.camera)
    DIR/reference_pose.json   optional {"T_cam_model": 4x4 row-major nested list, mm} (GT model->camera); also
                              {"R": 3x3 | 9, "t": 3} or BOP {"cam_R_m2c", "cam_t_m2c"} (cogpose.checks.parse_pose)
    DIR/view.json             optional {"obj_id", "scene_id", "im_id", "gt_id", "name"}

Conventions (docs/ARCHITECTURE.md): rgb ``uint8 [H, W, 3]``, depth ``float32 [H, W]`` in mm, mask
``bool [H, W]``, K ``float64 [3, 3]``, pose ``float64 [4, 4]`` model -> camera (``x_cam = R x_model + t``, mm).

Every problem raises :class:`cogpose.errors.InputError` whose message starts with the offending file (or the
array's name for views built in memory).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.data.validation import check_intrinsics, check_pose, parse_pose
from cogpose.errors import InputError, require

__all__ = [
    "RGBDView",
    "MIN_MASK_POINTS",
    "read_rgb",
    "read_depth",
    "read_mask",
    "write_depth_png",
    "check_intrinsics",
    "choose_depth_scale",
]

#: a view needs at least this many valid depth pixels inside its mask.
MIN_MASK_POINTS = 32

#: candidate depth scales for writing 16-bit depth, finest first (mm per PNG unit).
DEPTH_SCALES = (0.1, 1.0, 10.0)


# ----------------------------------------------------------------------------------------------- image I/O
def _open_image(path: Path):
    Image = require("PIL.Image", "data")
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        img = Image.open(path)
        img.load()
    except (OSError, SyntaxError, ValueError) as exc:  # PIL raises these for unreadable / truncated files
        raise InputError(f"{path}: cannot read image ({exc})") from exc
    return img


def read_rgb(path: str | Path) -> np.ndarray:
    """Read a colour (or gray) image as ``uint8 [H, W, 3]`` RGB.

    Gray images (BOP ``gray/`` datasets) are replicated to three channels, an alpha channel is dropped and
    16-bit gray is reduced to 8 bits.
    """
    path = Path(path)
    img = _open_image(path)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img).astype(np.float64)
        arr = np.clip(np.round(arr / 257.0), 0, 255).astype(np.uint8)
        return np.repeat(arr[..., None], 3, axis=-1)
    if img.mode == "F":
        raise InputError(f"{path}: floating-point image where an 8-bit colour image is expected")
    if img.mode != "RGB":
        img = img.convert("RGB")
    arr = np.asarray(img, dtype=np.uint8)
    return np.ascontiguousarray(arr)


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Read a 16-bit depth PNG and return depth in mm, ``float32 [H, W]`` (0 = missing).

    Raises :class:`InputError` for 8-bit, float or multi-channel depth images: real sensors store 16-bit
    integers and ``depth_mm = value * depth_scale``.
    """
    path = Path(path)
    img = _open_image(path)
    mode = img.mode
    if mode in ("I;16", "I;16B", "I;16L"):
        raw = np.asarray(img).astype(np.uint16)
    elif mode == "I" and (img.format or "").upper() == "PNG":
        # some Pillow versions decode 16-bit gray PNG as 32-bit "I"; PNG has at most 16 bits per channel
        raw = np.asarray(img)
        if raw.min() < 0 or raw.max() > 65535:
            raise InputError(f"{path}: depth values outside the 16-bit range")
        raw = raw.astype(np.uint16)
    elif mode in ("L", "P", "1", "LA"):
        raise InputError(f"{path}: 8-bit depth image; expected a 16-bit single-channel PNG (depth_mm = value * depth_scale)")
    elif mode in ("F", "I"):
        raise InputError(
            f"{path}: {'floating-point' if mode == 'F' else '32-bit integer'} depth image; expected a 16-bit "
            "single-channel PNG (depth_mm = value * depth_scale)"
        )
    else:
        raise InputError(f"{path}: depth image has mode {mode} ({len(img.getbands())} channels); expected a 16-bit single-channel PNG")
    return (raw.astype(np.float32) * np.float32(depth_scale)).astype(np.float32)


def read_mask(path: str | Path) -> np.ndarray:
    """Read an object mask as ``bool [H, W]``: any non-zero pixel (in any colour channel) is object."""
    path = Path(path)
    img = _open_image(path)
    if img.mode == "RGBA":
        img = img.convert("RGB")
    arr = np.asarray(img)
    if arr.ndim == 3:
        arr = arr.max(axis=-1)
    return arr > 0


def _write_png(path: Path, arr: np.ndarray) -> None:
    Image = require("PIL.Image", "data")
    Image.fromarray(arr).save(path)


def choose_depth_scale(depth_mm: np.ndarray) -> float:
    """Finest scale of :data:`DEPTH_SCALES` (0.1, 1, 10 mm per unit) at which ``depth_mm`` fits 16 bits."""
    dmax = float(np.max(depth_mm)) if depth_mm.size else 0.0
    for s in DEPTH_SCALES:
        if dmax / s <= 65535.0:
            return s
    raise InputError(f"depth: maximum {dmax:.1f} mm does not fit a 16-bit PNG even at {DEPTH_SCALES[-1]} mm per unit")


def write_depth_png(path: str | Path, depth_mm: np.ndarray, depth_scale: float | None = None) -> float:
    """Write ``depth_mm [H, W]`` as a 16-bit PNG (value = round(depth / scale)); returns the scale used."""
    depth_mm = np.asarray(depth_mm, dtype=np.float64)
    scale = choose_depth_scale(depth_mm) if depth_scale is None else float(depth_scale)
    raw = np.round(depth_mm / scale)
    if raw.max(initial=0) > 65535:
        raise InputError(f"{path}: depth does not fit 16 bits at depth_scale {scale}")
    _write_png(Path(path), raw.astype(np.uint16))
    return scale


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: invalid JSON ({exc})") from exc


# ----------------------------------------------------------------------------------------------- the view
@dataclass
class RGBDView:
    """One object instance seen in one RGB-D image.

    Attributes:
        rgb: ``uint8 [H, W, 3]`` colour image.
        depth: ``float32 [H, W]`` depth in mm, 0 = missing.
        K: ``float64 [3, 3]`` pinhole intrinsics (pixel centres at integer coordinates).
        mask: ``bool [H, W]`` object mask.
        pose: ``float64 [4, 4]`` GT model -> camera transform ``T_cam_model`` (mm) or ``None``.
        obj_id, scene_id, im_id, gt_id: BOP identifiers when known.
        name: free-form label used in logs and file names.
        sources: field name -> file it was read from (used to name files in error messages).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mask: np.ndarray
    pose: np.ndarray | None = None
    obj_id: int | None = None
    scene_id: int | None = None
    im_id: int | None = None
    gt_id: int | None = None
    name: str = ""
    sources: dict[str, str] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        # lossless normalisation only; everything else is checked by validate()
        rgb = np.asarray(self.rgb)
        if rgb.ndim == 2 and rgb.dtype == np.uint8:
            rgb = np.repeat(rgb[..., None], 3, axis=-1)
        self.rgb = rgb
        depth = np.asarray(self.depth)
        if depth.dtype.kind in "fiu":
            depth = depth.astype(np.float32, copy=False)
        self.depth = depth
        K = np.asarray(self.K)
        if K.dtype.kind in "fiu":
            K = K.astype(np.float64, copy=False)
        self.K = K
        mask = np.asarray(self.mask)
        if mask.dtype != np.bool_ and mask.dtype.kind in "iu":
            mask = mask > 0
        self.mask = mask
        if self.pose is not None:
            pose = np.asarray(self.pose)
            if pose.dtype.kind in "fiu":
                pose = pose.astype(np.float64, copy=False)
            self.pose = pose
        for key in ("obj_id", "scene_id", "im_id", "gt_id"):
            v = getattr(self, key)
            if v is not None:
                setattr(self, key, int(v))

    # ------------------------------------------------------------------ helpers
    def _src(self, key: str) -> str:
        return self.sources.get(key, key)

    @property
    def shape(self) -> tuple[int, int]:
        """Image size ``(H, W)``."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    @property
    def valid_mask(self) -> np.ndarray:
        """``bool [H, W]``: inside the object mask and with a depth measurement."""
        return self.mask & (self.depth > 0)

    def num_valid_points(self) -> int:
        """Number of mask pixels with valid depth."""
        return int(np.count_nonzero(self.valid_mask))

    def with_mask(self, mask: np.ndarray, name: str | None = None) -> "RGBDView":
        """A copy using another object mask (e.g. a detector's), ``mask bool [H, W]``."""
        sources = {k: v for k, v in self.sources.items() if k != "mask"}
        return dataclasses.replace(self, mask=np.asarray(mask).astype(bool), name=self.name if name is None else name, sources=sources)

    # ------------------------------------------------------------------ validation
    def validate(self, min_points: int = MIN_MASK_POINTS) -> "RGBDView":
        """Check shapes, dtypes and values; return ``self`` or raise :class:`InputError` naming the file."""
        rgb, depth, mask = self.rgb, self.depth, self.mask
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise InputError(f"{self._src('rgb')}: rgb must be uint8 [H, W, 3], got {rgb.dtype} {tuple(rgb.shape)}")
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise InputError(f"{self._src('depth')}: depth must be float32 [H, W] in mm, got {depth.dtype} {tuple(depth.shape)}")
        if not np.all(np.isfinite(depth)):
            n_bad = int(np.count_nonzero(~np.isfinite(depth)))
            raise InputError(f"{self._src('depth')}: depth contains {n_bad} NaN/inf values (use 0 for missing depth)")
        if depth.size and float(depth.min()) < 0:
            raise InputError(f"{self._src('depth')}: depth has negative values (min {float(depth.min())} mm)")
        if rgb.shape[:2] != depth.shape:
            raise InputError(
                f"{self._src('depth')}: image size {depth.shape[1]}x{depth.shape[0]} (WxH) differs from "
                f"{self._src('rgb')} {rgb.shape[1]}x{rgb.shape[0]}"
            )
        if mask.dtype != np.bool_ or mask.ndim != 2:
            raise InputError(f"{self._src('mask')}: mask must be bool [H, W], got {mask.dtype} {tuple(mask.shape)}")
        if mask.shape != depth.shape:
            raise InputError(
                f"{self._src('mask')}: mask size {mask.shape[1]}x{mask.shape[0]} (WxH) differs from "
                f"{self._src('depth')} {depth.shape[1]}x{depth.shape[0]}"
            )
        self.K = check_intrinsics(self.K, self._src("K"))
        if self.pose is not None:
            self.pose = check_pose(self.pose, self._src("pose"))
        if not mask.any():
            raise InputError(f"{self._src('mask')}: mask is empty")
        n = self.num_valid_points()
        if n < min_points:
            raise InputError(
                f"{self._src('depth')}: only {n} valid depth points inside the mask "
                f"({self._src('mask')}); at least {min_points} are needed"
            )
        return self

    # ------------------------------------------------------------------ geometry
    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Back-project the masked depth: ``(points float32 [N, 3] mm in the camera frame, uv int64 [N, 2])``."""
        from cogpose.geometry.pointcloud import backproject

        pts, uv = backproject(self.depth, self.K, self.mask)
        return np.asarray(pts, dtype=np.float32), np.asarray(uv, dtype=np.int64)

    def model_points_in_camera(self, model_points: np.ndarray) -> np.ndarray:
        """Model points ``[N, 3]`` (mm) posed by the GT ``pose`` into this camera frame, ``[N, 3]``."""
        if self.pose is None:
            raise InputError(f"{self.name or 'view'}: no GT pose")
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        return np.asarray(model_points, dtype=np.float64) @ R.T + t

    # ------------------------------------------------------------------ folder layout
    @classmethod
    def from_folder(cls, path: str | Path, mask: "np.ndarray | str | Path | None" = None, min_points: int = MIN_MASK_POINTS,
                    camera: str | Path | None = None) -> "RGBDView":
        """Load ``rgb.png, depth.png, mask.png, camera.json`` (+ optional ``reference_pose.json, view.json``).

        Args:
            path: the folder.
            mask: overrides ``mask.png``: a ``bool [H, W]`` array or a mask image path.
            min_points: minimum number of valid depth pixels inside the mask.
            camera: intrinsics file overriding the folder's; by default the first of
                :data:`cogpose.data.camera.CAMERA_FILES` (``camera.json``, ``camera_info.yaml``,
                ``calibration.yaml``, ...) present in the folder.
        """
        from cogpose.data.camera import CAMERA_FILES, find_camera_file, read_camera_file

        root = Path(path)
        if not root.is_dir():
            raise InputError(f"{root}: view folder not found")
        rgb_path = root / "rgb.png"
        if not rgb_path.is_file() and (root / "rgb.jpg").is_file():
            rgb_path = root / "rgb.jpg"
        depth_path = root / "depth.png"
        cam_path = Path(camera) if camera is not None else find_camera_file(root) or root / "camera.json"
        required = [rgb_path, depth_path, cam_path]
        mask_path: Path | None = None
        if mask is None:
            mask_path = root / "mask.png"
            required.append(mask_path)
        elif isinstance(mask, (str, Path)):
            mask_path = Path(mask)
            required.append(mask_path)
        missing = [str(p) for p in required if not p.is_file()]
        if missing:
            msg = f"{missing[0]}: file not found" + (f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else "")
            if camera is None and str(cam_path) in missing:
                msg += f"; intrinsics may also be in {', '.join(CAMERA_FILES[1:])}"
            raise InputError(msg)
        cam = read_camera_file(cam_path)
        K = cam.K
        depth = read_depth(depth_path, cam.depth_scale)
        cam.check_size(depth.shape, str(depth_path))
        rgb = read_rgb(rgb_path)
        if mask_path is not None:
            mask_arr = read_mask(mask_path)
            mask_src = str(mask_path)
        else:
            mask_arr = np.asarray(mask)
            if mask_arr.dtype != np.bool_:
                mask_arr = mask_arr > 0
            mask_src = "mask"
        k_src = f"{cam_path}: {'cam_K' if cam.format == 'camera.json' else 'intrinsics'}"
        sources = {"rgb": str(rgb_path), "depth": str(depth_path), "mask": mask_src, "K": k_src}
        pose = None
        pose_path = root / "reference_pose.json"
        if pose_path.is_file():

            pose = parse_pose(_read_json(pose_path), str(pose_path))
            sources["pose"] = str(pose_path)
        meta: dict[str, Any] = {}
        meta_path = root / "view.json"
        if meta_path.is_file():
            mj = _read_json(meta_path)
            if not isinstance(mj, dict):
                raise InputError(f"{meta_path}: expected a JSON object")
            meta = {k: mj.get(k) for k in ("obj_id", "scene_id", "im_id", "gt_id") if mj.get(k) is not None}
            if mj.get("name"):
                meta["name"] = str(mj["name"])
        meta.setdefault("name", root.name)
        view = cls(rgb=rgb, depth=depth, K=K, mask=mask_arr, pose=pose, sources=sources, **meta)
        return view.validate(min_points=min_points)

    def to_folder(self, path: str | Path, depth_scale: float | None = None) -> Path:
        """Write the folder layout read by :meth:`from_folder`; returns the folder.

        Depth is stored as 16-bit PNG with the finest of 0.1 / 1 / 10 mm per unit that fits (or ``depth_scale``).
        ``reference_pose.json`` is written when the GT pose is known.
        """
        self.validate(min_points=0)
        root = Path(path)
        root.mkdir(parents=True, exist_ok=True)
        _write_png(root / "rgb.png", np.ascontiguousarray(self.rgb, dtype=np.uint8))
        scale = write_depth_png(root / "depth.png", self.depth, depth_scale)
        _write_png(root / "mask.png", (self.mask.astype(np.uint8) * 255))
        with open(root / "camera.json", "w", encoding="utf-8") as f:
            json.dump({"cam_K": [float(x) for x in np.asarray(self.K).reshape(-1)], "depth_scale": scale}, f, indent=1)
        pose_path = root / "reference_pose.json"
        if self.pose is not None:
            with open(pose_path, "w", encoding="utf-8") as f:
                json.dump({"T_cam_model": np.asarray(self.pose, dtype=np.float64).tolist()}, f, indent=1)
        elif pose_path.exists():
            pose_path.unlink()
        meta = {k: getattr(self, k) for k in ("obj_id", "scene_id", "im_id", "gt_id")}
        meta["name"] = self.name
        with open(root / "view.json", "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=1)
        return root
