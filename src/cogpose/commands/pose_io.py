"""Reading view folders and writing pose outputs for the ``estimate`` commands (one and several references).

Nothing is written before the estimate succeeded, and every file is written to a temporary name and moved into
place (:func:`cogpose.io.atomic_write_bytes`), so an error never leaves a partial ``pose.json`` or picture behind.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError
from cogpose.geometry.transforms import pose_errors, rotation_angle_deg
from cogpose.io import to_jsonable

#: confidence above which a query point counts as overlapping the reference (``overlap`` in the output)
OVERLAP_CONF = 0.5


def _image_size(path: Path) -> tuple[int, int]:
    """``(H, W)`` of an image file from its header."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.size[1]), int(im.size[0])
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"{path}: cannot read image ({exc})") from exc


def load_mask_file(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A mask file -> ``bool [H, W]``: an image (non-zero = object) or a COCO-RLE JSON.

    The JSON may be an RLE ``{"counts", "size"}``, a COCO annotation ``{"segmentation": RLE | polygons}`` or a
    list holding exactly one of these. ``shape`` (H, W) is checked (and needed for polygons).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    if path.suffix.lower() == ".json":
        from cogpose.data.detections import decode_segmentation

        try:
            with open(path, encoding="utf-8") as f:
                obj = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: invalid JSON ({exc})") from exc
        if isinstance(obj, list):
            if len(obj) != 1 or not isinstance(obj[0], dict):
                raise InputError(f"{path}: holds {len(obj)} entries; give a file with exactly one mask (RLE or COCO annotation)")
            obj = obj[0]
        if not isinstance(obj, dict):
            raise InputError(f"{path}: expected a COCO RLE {{\"counts\", \"size\"}} or an annotation with \"segmentation\"")
        seg = obj.get("segmentation", obj)
        mask = decode_segmentation(seg, shape=None if isinstance(seg, dict) else shape, name=str(path))
    else:
        from cogpose.data.views import read_mask

        mask = read_mask(path)
    if shape is not None and tuple(mask.shape) != tuple(shape):
        raise InputError(
            f"{path}: mask size {mask.shape[1]}x{mask.shape[0]} (WxH) differs from the depth image {shape[1]}x{shape[0]}"
        )
    if not mask.any():
        raise InputError(f"{path}: mask is empty")
    return mask


def mask_source(role: str, mask_file: Any = None, box: Any = None, point: Any = None) -> str | None:
    """What the ``role`` view's mask comes from, for the result JSON (``None``: the folder's ``mask.png``)."""
    if box is not None:
        return f"depth segmentation of --{role}-box {box}"
    if point is not None:
        return f"depth segmentation of --{role}-point {point}"
    return str(mask_file) if mask_file else None


def load_view(folder: str | Path, mask_file: str | Path | None = None, role: str = "query",
              camera: str | Path | None = None, box: Any = None, point: Any = None):
    """Load a view folder (optionally with another mask file, camera file or a box / point prompt) as a validated
    :class:`RGBDView`. A prompt segments the object from depth (:mod:`cogpose.data.segment`) and replaces
    ``mask.png``; a prompt together with a mask file is an error."""
    from cogpose.data.views import MIN_MASK_POINTS, RGBDView

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: {role} view folder not found")
    mask_opt = "--mask" if role == "query" else "--reference-mask"
    if box is not None and point is not None:
        raise InputError(f"--{role}-box and --{role}-point: give one prompt, not both")
    if (box is not None or point is not None) and mask_file is not None:
        raise InputError(f"{mask_opt} {mask_file} and --{role}-{'box' if box is not None else 'point'}: give a mask "
                         "file or a prompt, not both")
    if box is not None or point is not None:
        from cogpose.data.segment import segment_folder

        seg = segment_folder(folder, box=box, point=point, camera=camera, box_name=f"--{role}-box",
                             point_name=f"--{role}-point")
        view = RGBDView.from_folder(folder, mask=seg.mask, min_points=0, camera=camera)
        view.sources["mask"] = mask_source(role, box=box, point=point)
        return view.validate(min_points=MIN_MASK_POINTS)
    if mask_file is None:
        if not (folder / "mask.png").is_file() and role == "query":  # no mask, no prompt: detect (cogpose.detect)
            from cogpose.detect.io import load_scene

            return load_scene(folder, camera, name="--query")
        if not (folder / "mask.png").is_file():
            raise InputError(f"{folder / 'mask.png'}: file not found (give {mask_opt} FILE, or segment the object "
                             f"from depth with --{role}-box X0,Y0,X1,Y1 or --{role}-point U,V)")
        return RGBDView.from_folder(folder, camera=camera)
    mask_file = Path(mask_file)
    depth_path = folder / "depth.png"
    if not depth_path.is_file():
        raise InputError(f"{depth_path}: file not found")
    mask = load_mask_file(mask_file, _image_size(depth_path))
    view = RGBDView.from_folder(folder, mask=mask, min_points=0, camera=camera)
    view.sources["mask"] = str(mask_file)
    return view.validate(min_points=MIN_MASK_POINTS)


# ------------------------------------------------------------------------------------------------ result
def _estimator_info(estimator: Any) -> tuple[Any, Any]:
    """(backbone name, checkpoint description) of a :class:`~cogpose.estimator.PoseEstimator`."""
    backbone = getattr(estimator, "backbone_name", None)
    path = getattr(estimator, "checkpoint", None)
    if path is None:
        return backbone, None
    checkpoint: dict[str, Any] = {"path": str(path)}
    try:
        from cogpose.inference.checkpoint import read_checkpoint_info

        info = read_checkpoint_info(path)
        checkpoint.update({k: info.get(k) for k in ("cogpose_version", "format_version", "size_bytes", "num_parameters")})
        meta = info.get("meta") or {}
        checkpoint["meta"] = {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}
    except ImportError:  # pragma: no cover - estimator always present with the command
        pass
    return backbone, checkpoint


def dumps(doc: Any) -> str:
    """JSON text with one key per line but every innermost list of numbers on one line (readable matrices)."""
    import re

    text = json.dumps(to_jsonable(doc), indent=1)
    number_list = re.compile(r"\[\s*(-?[\d.eE+-]+(?:\s*,\s*-?[\d.eE+-]+)*)\s*\]")
    return number_list.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)


def overlap_fraction(conf_query: np.ndarray, threshold: float = OVERLAP_CONF) -> float:
    """Fraction of query points with confidence above ``threshold`` (0 for no points)."""
    c = np.asarray(conf_query, dtype=np.float64).reshape(-1)
    return float(np.mean(c > threshold)) if c.size else 0.0


def alternatives_json(result: Any) -> list[dict[str, Any]]:
    """``PoseResult.alternatives`` for the JSON: each pose, its score, source and rotation from the returned pose."""
    alts = getattr(result, "alternatives", None) or []
    if not alts:
        return []
    import torch

    R0 = torch.as_tensor(np.asarray(alts[0]["T"])[:3, :3])
    out = []
    for a in alts:
        T = np.asarray(a["T"], dtype=np.float64)
        gap = float(rotation_angle_deg(R0.T @ torch.as_tensor(T[:3, :3])))
        out.append({"T_query_reference": T.tolist(), "score": float(a["score"]), "source": str(a["source"]),
                    "rotation_from_returned_deg": gap})  # fmt: skip
    return out


def _robust_iters(estimator: Any) -> int:
    """The network's ``matching.robust_iters`` (0: the paper's soft solve; also for models without that conf)."""
    matching = getattr(getattr(getattr(estimator, "model", None), "conf", None), "matching", None)
    return int(getattr(matching, "robust_iters", 0) or 0)


def build_result_json(query: Any, reference: Any, result: Any, estimator: Any, device: Any, report: Any,
                      T_r_model: np.ndarray | None, sources: dict[str, Any]) -> dict[str, Any]:
    """The JSON document written by ``--out`` (see docs/USAGE.md for the fields)."""
    import cogpose

    T = np.asarray(result.T, dtype=np.float64)
    backbone, checkpoint = _estimator_info(estimator)
    doc: dict[str, Any] = {
        "cogpose_version": cogpose.__version__,
        "convention": "x_query = R @ x_reference + t (reference camera -> query camera, millimetres)",
        **sources,
        "R": T[:3, :3].tolist(),
        "t": T[:3, 3].tolist(),
        "T_query_reference": T.tolist(),
        "score": float(result.score),
        "alternatives": alternatives_json(result),
        "ambiguous": bool(getattr(result, "ambiguous", False)),
        "ambiguity": to_jsonable(getattr(result, "ambiguity", None) or {}),
        "overlap": overlap_fraction(result.conf_query),
        "num_points": {"query": int(len(result.points_query)), "reference": int(len(result.points_reference))},
        "sampling": {"n_fine": getattr(estimator, "n_fine", None), "n_coarse": getattr(estimator, "n_coarse", None)},
        "robust_solve": _robust_iters(estimator),
        "timings": {str(k): float(v) for k, v in (getattr(result, "timings", None) or {}).items()},
        "backbone": backbone,
        "checkpoint": checkpoint,
        "device": str(device),
        "checks": {
            "median_depth_mm": {"query": report.query.median_depth_mm, "reference": report.reference.median_depth_mm},
            "size_mm": {"query": report.query.size_mm, "reference": report.reference.size_mm},
            "scale_ratio": report.scale_ratio,
        },
        "warnings": list(report.warnings),
    }
    novel = (getattr(result, "extra", None) or {}).get("novel_view")
    if novel is not None:  # --novel-views: the rendering of the reference the query was matched to
        doc["novel_view"] = to_jsonable(novel)
    if T_r_model is not None:
        T_q_model = T @ np.asarray(T_r_model, dtype=np.float64)
        doc["object_pose"] = {
            "frame": "model -> query camera (x_query = R @ x_model + t, mm)",
            "T_cam_model": T_q_model.tolist(),
            "R": T_q_model[:3, :3].tolist(),
            "t": T_q_model[:3, 3].tolist(),
        }
    if query.pose is not None and T_r_model is not None:
        T_true = np.asarray(query.pose, dtype=np.float64) @ np.linalg.inv(np.asarray(T_r_model, dtype=np.float64))
        re, te = map(float, pose_errors(T, T_true))
        doc["ground_truth"] = {"T_query_reference": T_true.tolist(), "rotation_error_deg": re, "translation_error_mm": te}
    return doc


def _write_outputs(files: dict[Path, bytes]) -> None:
    """Write every file atomically; only called once everything was computed."""
    from cogpose.vis.common import atomic_write_bytes

    for path, data in files.items():
        atomic_write_bytes(data, path)


def _check_output_paths(args: argparse.Namespace) -> None:
    """Fail before the (slow) estimate when an output cannot be written (e.g. --out is a folder)."""
    for opt, val in (("--out", args.out), ("--vis", args.vis)):
        if val and Path(val).is_dir():
            raise InputError(f"{opt} {val}: is a folder; give a file name")
    if args.vis_dir and Path(args.vis_dir).exists() and not Path(args.vis_dir).is_dir():
        raise InputError(f"--vis-dir {args.vis_dir}: exists and is not a folder")


def write_and_report(args: argparse.Namespace, query: Any, reference: Any, result: Any, T_gt: np.ndarray | None,
                     doc: dict, lines: list[str]) -> None:
    """Write the pictures of ``--vis`` / ``--vis-dir`` and the JSON of ``--out`` (all only now, atomically); with
    ``--out`` print ``lines`` and what was written, without it print the JSON."""
    files: dict[Path, bytes] = {}
    if args.vis or args.vis_dir:
        from cogpose.vis.common import encode_png
        from cogpose.vis.report import PICTURE_FILES, make_pictures

        which = list(PICTURE_FILES) if args.vis_dir else ["overlay"]
        pics = make_pictures(query, reference, result, T_gt=T_gt, which=which)
        if args.vis:
            files[Path(args.vis)] = encode_png(pics["overlay"])
        if args.vis_dir:
            for name, img in pics.items():
                files[Path(args.vis_dir) / PICTURE_FILES[name]] = encode_png(img)
    text = dumps(doc)
    if args.out:
        files[Path(args.out)] = (text + "\n").encode("utf-8")
    _write_outputs(files)
    if args.out:
        for line in lines:
            print(line)
        print(f"wrote {args.out}" + "".join(f", {p}" for p in files if str(p) != str(args.out)))
    else:
        print(text)
        for p in files:
            print(f"wrote {p}", file=sys.stderr)
