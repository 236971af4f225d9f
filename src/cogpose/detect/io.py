"""Scene folders for the detector and its picture.

A scene folder is a view folder (:mod:`cogpose.data.views`) without ``mask.png``: ``rgb.png`` (or ``rgb.jpg``),
``depth.png`` and a camera file (``camera.json``, ``camera_info.yaml``, ``calibration.yaml``, ...); an optional
``view.json`` gives the BOP ``scene_id`` / ``im_id`` written into the detections.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cogpose.errors import InputError

__all__ = ["load_scene", "detections_picture"]


def load_scene(folder: str | Path, camera: str | Path | None = None, name: str = "--scene") -> Any:
    """A scene folder -> :class:`~cogpose.data.views.RGBDView` with an empty mask (not validated as an object
    view). Raises :class:`InputError` naming the file: folder, colour image, depth or camera missing."""
    from cogpose.data.camera import folder_camera
    from cogpose.data.views import RGBDView, read_depth, read_rgb

    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{name} {root}: scene folder not found")
    depth_path = root / "depth.png"
    if not depth_path.is_file():
        raise InputError(f"{depth_path}: file not found; the scene needs its depth image to be searched")
    rgb_path = root / "rgb.png"
    if not rgb_path.is_file() and (root / "rgb.jpg").is_file():
        rgb_path = root / "rgb.jpg"
    if not rgb_path.is_file():
        raise InputError(f"{rgb_path}: file not found; the scene needs its colour image")
    cam = folder_camera(root, camera)
    depth = read_depth(depth_path, cam.depth_scale)
    cam.check_size(depth.shape, str(depth_path))
    rgb = read_rgb(rgb_path)
    if rgb.shape[:2] != depth.shape:
        raise InputError(f"{rgb_path}: size {rgb.shape[1]}x{rgb.shape[0]} differs from {depth_path} "
                         f"{depth.shape[1]}x{depth.shape[0]}")
    meta: dict[str, Any] = {}
    meta_path = root / "view.json"
    if meta_path.is_file():
        try:
            mj = json.loads(meta_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{meta_path}: invalid JSON ({exc})") from exc
        if isinstance(mj, dict):
            meta = {k: mj[k] for k in ("scene_id", "im_id") if mj.get(k) is not None}
    return RGBDView(rgb=rgb, depth=depth, K=cam.K, mask=np.zeros(depth.shape, bool), name=root.name,
                    sources={"rgb": str(rgb_path), "depth": str(depth_path), "K": str(cam.path)}, **meta)


COLOURS = ((40, 220, 60), (255, 170, 30), (40, 140, 255), (230, 60, 200), (250, 250, 60))


def detections_picture(scene: Any, reference: Any, detections: Sequence[Any], found: bool | None = None,
                       threshold: float | None = None) -> np.ndarray:
    """``uint8 [H, W', 3]``: the scene with the detections' masks tinted and outlined (best in green, then
    orange, blue, ...), ranked with their scores, next to the reference's masked object crop."""
    from scipy import ndimage

    from cogpose.vis.common import side_by_side
    from cogpose.vis.panel import _text

    img = np.asarray(scene.rgb).astype(np.float32).copy()
    H, W = img.shape[:2]
    labels = []
    for rank in reversed(range(len(detections))):
        d = detections[rank]
        m = d.mask((H, W))
        col = np.array(COLOURS[rank % len(COLOURS)], np.float32)
        img[m] = 0.55 * img[m] + 0.45 * col
        edge = m & ~ndimage.binary_erosion(m, iterations=2)
        img[edge] = col
    out = img.astype(np.uint8)
    for rank in reversed(range(len(detections))):  # the best drawn last, on top
        d = detections[rank]
        x, y = int(d.bbox[0]), int(d.bbox[1])
        out = _text(out, [f"#{rank + 1} {d.score:.2f}"], (min(max(x, 2), W - 60), max(y - 20 - 18 * rank, 2)), size=14)
    if found is not None:
        head = "found" if found else "NOT FOUND"
        if threshold is not None:
            head += f" (threshold {threshold:.2f})"
        labels.append(head)
    if labels:
        out = _text(out, labels, (6, 6), size=16)
    ref_m = np.asarray(reference.mask, bool)
    ys, xs = np.nonzero(ref_m)
    crop = np.asarray(reference.rgb)[ys.min():ys.max() + 1, xs.min():xs.max() + 1].astype(np.float32)
    crop[~ref_m[ys.min():ys.max() + 1, xs.min():xs.max() + 1]] *= 0.25
    scale = min(1.0, 0.6 * H / crop.shape[0], 0.4 * W / crop.shape[1])
    if scale < 1.0:
        from PIL import Image

        crop = np.asarray(Image.fromarray(crop.astype(np.uint8)).resize(
            (max(1, int(crop.shape[1] * scale)), max(1, int(crop.shape[0] * scale)))), np.float32)
    panel = np.zeros((H, max(crop.shape[1] + 12, 110), 3), np.uint8)
    panel[30:30 + crop.shape[0], 6:6 + crop.shape[1]] = crop.astype(np.uint8)[: H - 30]
    panel = _text(panel, ["reference"], (6, 6), size=14)
    return side_by_side([out, panel])
