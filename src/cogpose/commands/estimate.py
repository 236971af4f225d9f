"""``cogpose estimate``: the relative pose between a query and a reference RGB-D view of one object.

Each view is a folder in the :class:`~cogpose.data.views.RGBDView` layout (``rgb.png``, ``depth.png``,
``mask.png``, ``camera.json``; see docs/USAGE.md). The result is the reference camera -> query camera transform
``x_q = R x_r + t`` (mm). With the object pose in the reference camera (``--reference-pose`` or the reference
folder's ``reference_pose.json``) the object pose in the query camera ``T_q_model = T_q_r T_r_model`` is
reported too, and when the query folder also holds its GT pose the error against it.

Nothing is written before the estimate succeeded, and every file is written to a temporary name and moved into
place (``os.replace``), so an error never leaves a partial ``pose.json`` or picture behind.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError

HELP = "estimate the pose between a query and a reference RGB-D view folder (rgb/depth/mask/camera.json)"

#: confidence above which a query point counts as overlapping the reference (``overlap`` in the output)
OVERLAP_CONF = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--query", required=True, metavar="DIR", help="query view folder")
    parser.add_argument("--reference", required=True, metavar="DIR", action="append",
                        help="reference view folder; repeat it for several references of the object, each with its "
                             "reference_pose.json: the best-scored one wins (docs/USAGE.md, several references)")
    parser.add_argument("--fuse", action="store_true",
                        help="with several references: average the pose over the references that agree with the "
                             "winner, weighted by score (default: the winner's pose)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the result JSON here (default: print it to stdout)")
    parser.add_argument("--vis", metavar="PNG", default=None, help="write the pose overlay picture here")
    parser.add_argument("--vis-dir", metavar="DIR", default=None,
                        help="write all pictures here: overlay.png, heatmap.png, matches.png, clouds.png")
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    parser.add_argument("--pipeline", choices=["full", "paper"], default="full",
                        help="full (default): the network, then hypotheses, verification and an ICP polish; "
                             "paper: exactly the paper's inference (one coarse and one fine pass)")
    parser.add_argument("--checkpoint", metavar="PATH", default=None,
                        help="model checkpoint (default: the shipped cogpose/assets/cog_default.pt)")
    parser.add_argument("--reference-pose", metavar="JSON", default=None,
                        help="object pose in the reference camera (model -> reference camera 4x4, mm) to also "
                             "output the object pose in the query camera (default: DIR/reference_pose.json of "
                             "--reference when present)")
    parser.add_argument("--mask", metavar="FILE", default=None,
                        help="query mask instead of QUERY/mask.png: an image or a COCO-RLE JSON")
    parser.add_argument("--reference-mask", metavar="FILE", default=None,
                        help="reference mask instead of REFERENCE/mask.png: an image or a COCO-RLE JSON")
    for role in ("query", "reference"):
        parser.add_argument(f"--{role}-box", metavar="X0,Y0,X1,Y1", default=None,
                            help=f"segment the {role} object from depth inside this box (pixels, corners inclusive) "
                                 f"instead of reading a mask (cogpose segment); overrides {role.upper()}/mask.png")
        parser.add_argument(f"--{role}-point", metavar="U,V", default=None,
                            help=f"segment the {role} object under this pixel from depth (cogpose segment)")
        parser.add_argument(f"--{role}-camera", metavar="FILE", default=None,
                            help=f"{role} intrinsics file instead of the folder's camera.json / camera_info.yaml / "
                                 "calibration.yaml (ROS CameraInfo and OpenCV YAML/JSON accepted)")
    parser.add_argument("--allow-scale-mismatch", action="store_true",
                        help="only warn when the two clouds differ in size by more than 3x")
    parser.add_argument("--seed", type=int, default=0, help="seed of the point sampling (default 0)")
    parser.add_argument("--points", metavar="N_FINE,N_COARSE", default=None,
                        help="points per view for the fine / coarse phase (default: the checkpoint's, 1024,256 for "
                             "the shipped one; 512,128 is ~2.3x faster and a little less accurate above 90 deg)")


# ------------------------------------------------------------------------------------------------ inputs
def parse_points(text: str | None) -> dict[str, int]:
    """``"1024,256"`` -> ``{"n_fine": 1024, "n_coarse": 256}`` (``{}`` for None); InputError naming ``--points``."""
    if text is None:
        return {}
    parts = [p.strip() for p in str(text).split(",")]
    try:
        n_fine, n_coarse = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--points: expected N_FINE,N_COARSE (two integers, e.g. 512,128), got {text!r}") from None
    if n_fine < 3 or n_coarse < 3 or n_coarse > n_fine:
        raise InputError(f"--points: need 3 <= N_COARSE <= N_FINE, got {n_fine},{n_coarse}")
    return {"n_fine": n_fine, "n_coarse": n_coarse}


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
        from cogpose.estimator import read_checkpoint_info

        info = read_checkpoint_info(path)
        checkpoint.update({k: info.get(k) for k in ("cogpose_version", "format_version", "size_bytes", "num_parameters")})
        meta = info.get("meta") or {}
        checkpoint["meta"] = {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}
    except ImportError:  # pragma: no cover - estimator always present with the command
        pass
    return backbone, checkpoint


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    if hasattr(x, "item") and callable(x.item):  # torch scalars
        try:
            return x.item()
        except (ValueError, RuntimeError):
            pass
    return str(x)


def dumps(doc: Any) -> str:
    """JSON text with one key per line but every innermost list of numbers on one line (readable matrices)."""
    import re

    text = json.dumps(_jsonable(doc), indent=1)
    number_list = re.compile(r"\[\s*(-?[\d.eE+-]+(?:\s*,\s*-?[\d.eE+-]+)*)\s*\]")
    return number_list.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", text)


def overlap_fraction(conf_query: np.ndarray, threshold: float = OVERLAP_CONF) -> float:
    """Fraction of query points with confidence above ``threshold`` (0 for no points)."""
    c = np.asarray(conf_query, dtype=np.float64).reshape(-1)
    return float(np.mean(c > threshold)) if c.size else 0.0


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm) between two 4x4 transforms."""
    from cogpose.geometry.transforms import rotation_error_deg, translation_error

    T_est = np.asarray(T_est, dtype=np.float64)
    T_true = np.asarray(T_true, dtype=np.float64)
    return (float(rotation_error_deg(T_est[:3, :3], T_true[:3, :3])),
            float(translation_error(T_est[:3, 3], T_true[:3, 3])))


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
        "overlap": overlap_fraction(result.conf_query),
        "num_points": {"query": int(len(result.points_query)), "reference": int(len(result.points_reference))},
        "sampling": {"n_fine": getattr(estimator, "n_fine", None), "n_coarse": getattr(estimator, "n_coarse", None)},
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
        re, te = pose_errors(T, T_true)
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


def run(args: argparse.Namespace) -> int:
    from cogpose.checks import check_pair, load_pose_file, resolve_device

    if isinstance(args.reference, list):  # --reference may be repeated
        if len(args.reference) > 1:
            from cogpose.commands.estimate_multi import run_multi

            return run_multi(args)
        args.reference = args.reference[0]
    _check_output_paths(args)
    device = resolve_device(args.device)
    query = load_view(args.query, args.mask, "query", args.query_camera, args.query_box, args.query_point)
    reference = load_view(args.reference, args.reference_mask, "reference", args.reference_camera,
                          args.reference_box, args.reference_point)
    T_r_model = None
    pose_source = None
    if args.reference_pose:
        T_r_model = load_pose_file(args.reference_pose)
        pose_source = str(args.reference_pose)
    elif reference.pose is not None:
        T_r_model = np.asarray(reference.pose, dtype=np.float64)
        pose_source = str(Path(args.reference) / "reference_pose.json")
    from cogpose.detect import mask_query, needs_mask

    detected = needs_mask(query)
    if detected:  # no query mask and no prompt: find the reference's object in the query first
        query = mask_query(None, query, reference)
        print(f"cogpose estimate: no query mask: {query.sources['mask']}", file=sys.stderr)
    report = check_pair(query, reference, allow_scale_mismatch=args.allow_scale_mismatch)
    for w in report.warnings:
        print(f"cogpose estimate: warning: {w}", file=sys.stderr)

    from cogpose.estimator import PoseEstimator

    t0 = time.perf_counter()
    estimator = PoseEstimator.from_pretrained(args.checkpoint, device=device, seed=args.seed, pipeline=args.pipeline,
                                              **parse_points(args.points))  # fmt: skip
    t_load = time.perf_counter() - t0
    result = estimator.estimate(query, reference)
    sources = {"query": str(args.query), "reference": str(args.reference),
               "query_mask": mask_source("query", args.mask, args.query_box, args.query_point),
               "reference_mask": mask_source("reference", args.reference_mask, args.reference_box,
                                             args.reference_point),
               "query_camera": str(args.query_camera) if args.query_camera else None,
               "reference_camera": str(args.reference_camera) if args.reference_camera else None,
               "reference_pose_source": pose_source}
    doc = build_result_json(query, reference, result, estimator, device, report, T_r_model, sources)
    doc["timings"].setdefault("load_model", t_load)
    if detected:
        doc["query_mask"], doc["detection"] = query.sources["mask"], query.detection.summary()

    T_gt = None
    if query.pose is not None and T_r_model is not None:
        T_gt = np.asarray(doc["ground_truth"]["T_query_reference"])
    lines = [f"score {doc['score']:.3f}  overlap {doc['overlap']:.2f}  "
             f"t = {np.round(np.asarray(doc['T_query_reference'])[:3, 3], 1).tolist()} mm"]
    if detected:
        lines.insert(0, f"query mask: {query.sources['mask']}")
    if "ground_truth" in doc:
        gt = doc["ground_truth"]
        lines.append(f"error vs GT: rotation {gt['rotation_error_deg']:.2f} deg, translation {gt['translation_error_mm']:.1f} mm")
    write_and_report(args, query, reference, result, T_gt, doc, lines)
    return 0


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
