"""Low-level parsing of the BOP file formats (JSON annotations and PLY models).

Everything here is plain numpy; no dataset logic (that is :class:`cogpose.data.bop.BopDataset`). The formats
are described in ``docs/bop_datasets_format.md`` of the BOP toolkit:

* ``scene_gt.json``: ``{im_id: [{"cam_R_m2c": [9] row-major, "cam_t_m2c": [3] mm, "obj_id": int}, ...]}``,
  the pose maps model to camera coordinates, ``x_cam = R x_model + t``.
* ``scene_camera.json``: ``{im_id: {"cam_K": [9] row-major, "depth_scale": s, ["cam_R_w2c", "cam_t_w2c"]}}``
  with ``depth_mm = png_value * depth_scale``.
* ``scene_gt_info.json``: ``{im_id: [{"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid",
  "px_count_visib", "visib_fract"}, ...]}`` in the order of ``scene_gt.json``.
* ``models_info.json``: ``{obj_id: {"diameter", "min_x", ..., "symmetries_discrete": [[16] row-major 4x4],
  "symmetries_continuous": [{"axis": [3], "offset": [3]}]}}``.
* ``test_targets_bop19.json``: ``[{"scene_id", "im_id", "obj_id", "inst_count"}, ...]``.

All loaders raise :class:`cogpose.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.errors import InputError
from cogpose.io import atomic_write_json

__all__ = [
    "PlyMesh",
    "load_json",
    "save_json",
    "load_scene_gt",
    "load_scene_camera",
    "load_scene_gt_info",
    "load_models_info",
    "load_targets",
    "load_ply",
    "symmetry_transformations",
    "symmetry_arrays",
]


# ----------------------------------------------------------------------------------------------- JSON


def _keys_to_int(obj: dict) -> dict:
    out = {}
    for k, v in obj.items():
        if isinstance(k, str) and k.lstrip("-").isdigit():
            out[int(k)] = v
        else:
            out[k] = v
    return out


def load_json(path: str | Path, keys_to_int: bool = False) -> Any:
    """Read a JSON file; with ``keys_to_int`` every digit-only key (at any depth) becomes an ``int``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            if keys_to_int:
                return json.load(f, object_hook=_keys_to_int)
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc


def save_json(path: str | Path, content: Any, indent: int | None = 2) -> None:
    """Write ``content`` (dicts / lists / numpy arrays) as JSON, atomically (:func:`cogpose.io.atomic_write_json`)."""
    atomic_write_json(content, path, indent=indent)


def _as_matrix(values: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != int(np.prod(shape)):
        raise InputError(f"{what}: expected {int(np.prod(shape))} numbers, got {arr.size}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: contains non-finite values")
    return arr


# ------------------------------------------------------------------------------------- annotations


def load_scene_gt(path: str | Path) -> dict[int, list[dict]]:
    """``scene_gt.json`` -> ``{im_id: [{"obj_id": int, "R": float64[3, 3], "t": float64[3] mm}, ...]}``.

    The list order is the ``gt_id`` order (mask files ``IMID_GTID.png``). Rotations are returned exactly as stored
    (BOP ground truth is not always perfectly orthonormal).
    """
    raw = load_json(path, keys_to_int=True)
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected an object mapping image ids to lists of poses")
    out: dict[int, list[dict]] = {}
    for im_id, gts in raw.items():
        if not isinstance(im_id, int) or not isinstance(gts, list):
            raise InputError(f"{path}: entry {im_id!r} is not 'im_id: [poses]'")
        lst = []
        for gt_id, gt in enumerate(gts):
            where = f"{path}: image {im_id} gt {gt_id}"
            try:
                R = _as_matrix(gt["cam_R_m2c"], (3, 3), f"{where} cam_R_m2c")
                t = _as_matrix(gt["cam_t_m2c"], (3,), f"{where} cam_t_m2c")
                obj_id = int(gt["obj_id"])
            except KeyError as exc:
                raise InputError(f"{where}: missing key {exc}") from exc
            lst.append({"obj_id": obj_id, "R": R, "t": t})
        out[im_id] = lst
    return out


def load_scene_camera(path: str | Path) -> dict[int, dict]:
    """``scene_camera.json`` -> ``{im_id: {"K": float64[3, 3], "depth_scale": float, ...}}``.

    When present, ``"R_w2c"`` (float64[3, 3]) and ``"t_w2c"`` (float64[3], mm) are parsed too; any other keys
    are passed through unchanged.
    """
    raw = load_json(path, keys_to_int=True)
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected an object mapping image ids to cameras")
    out: dict[int, dict] = {}
    for im_id, cam in raw.items():
        where = f"{path}: image {im_id}"
        if not isinstance(cam, dict) or "cam_K" not in cam:
            raise InputError(f"{where}: missing 'cam_K'")
        entry = {k: v for k, v in cam.items() if k not in ("cam_K", "cam_R_w2c", "cam_t_w2c")}
        entry["K"] = _as_matrix(cam["cam_K"], (3, 3), f"{where} cam_K")
        entry["depth_scale"] = float(cam.get("depth_scale", 1.0))
        if "cam_R_w2c" in cam:
            entry["R_w2c"] = _as_matrix(cam["cam_R_w2c"], (3, 3), f"{where} cam_R_w2c")
        if "cam_t_w2c" in cam:
            entry["t_w2c"] = _as_matrix(cam["cam_t_w2c"], (3,), f"{where} cam_t_w2c")
        out[im_id] = entry
    return out


def load_scene_gt_info(path: str | Path) -> dict[int, list[dict]]:
    """``scene_gt_info.json`` -> ``{im_id: [{"visib_fract": float, "px_count_visib": int, "bbox_visib": [4],
    ...}, ...]}`` in ``gt_id`` order (values as stored)."""
    raw = load_json(path, keys_to_int=True)
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected an object mapping image ids to lists")
    for im_id, infos in raw.items():
        if not isinstance(infos, list):
            raise InputError(f"{path}: image {im_id} is not a list")
    return raw


def load_models_info(path: str | Path) -> dict[int, dict]:
    """``models_info.json`` -> ``{obj_id: info}`` with the symmetries parsed into arrays.

    ``info["diameter"]`` is a float (mm). ``info["symmetries_discrete"]`` becomes float64[K, 4, 4] (model -> model,
    translation in mm; shape [0, 4, 4] when absent) and ``info["symmetries_continuous"]`` a list of
    ``{"axis": float64[3], "offset": float64[3]}`` (empty when absent). Other keys are kept as stored.
    """
    raw = load_json(path, keys_to_int=True)
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected an object mapping object ids to infos")
    out: dict[int, dict] = {}
    for obj_id, info in raw.items():
        where = f"{path}: object {obj_id}"
        if not isinstance(info, dict) or "diameter" not in info:
            raise InputError(f"{where}: missing 'diameter'")
        entry = dict(info)
        entry["diameter"] = float(info["diameter"])
        disc = info.get("symmetries_discrete", []) or []
        entry["symmetries_discrete"] = (
            np.stack([_as_matrix(s, (4, 4), f"{where} symmetries_discrete[{i}]") for i, s in enumerate(disc)])
            if disc
            else np.zeros((0, 4, 4))
        )
        cont = info.get("symmetries_continuous", []) or []
        entry["symmetries_continuous"] = [
            {
                "axis": _as_matrix(c["axis"], (3,), f"{where} symmetries_continuous[{i}].axis"),
                "offset": _as_matrix(c.get("offset", [0, 0, 0]), (3,), f"{where} symmetries_continuous[{i}].offset"),
            }
            for i, c in enumerate(cont)
        ]
        out[int(obj_id)] = entry
    return out


def load_targets(path: str | Path) -> list[dict]:
    """``test_targets_bop19.json`` -> ``[{"scene_id", "im_id", "obj_id", "inst_count"}, ...]`` (ints)."""
    raw = load_json(path)
    if not isinstance(raw, list):
        raise InputError(f"{path}: expected a list of targets")
    out = []
    for i, tg in enumerate(raw):
        try:
            out.append(
                {
                    "scene_id": int(tg["scene_id"]),
                    "im_id": int(tg["im_id"]),
                    "obj_id": int(tg["obj_id"]),
                    "inst_count": int(tg.get("inst_count", 1)),
                }
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: target {i} is malformed ({exc})") from exc
    return out


# ------------------------------------------------------------------------------------------------ PLY


@dataclass
class PlyMesh:
    """A mesh read from a PLY file (units as stored; BOP models are in mm).

    vertices float64[N, 3]; normals float64[N, 3] | None; faces int64[F, 3] | None (triangles; polygons are fanned);
    colors uint8[N, 3] | None.
    """

    vertices: np.ndarray
    normals: np.ndarray | None = None
    faces: np.ndarray | None = None
    colors: np.ndarray | None = None

    @property
    def pts(self) -> np.ndarray:
        """Alias of ``vertices`` (the BOP toolkit's name)."""
        return self.vertices


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _parse_ply_header(f, path: Path) -> tuple[str, list[dict]]:
    first = f.readline().strip()
    if first != b"ply":
        raise InputError(f"{path}: not a PLY file")
    fmt = None
    elements: list[dict] = []
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append({"name": words[1], "count": int(words[2]), "props": []})
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element")
            if words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise InputError(f"{path}: unknown PLY list type in {line!r}")
                elements[-1]["props"].append((words[4], "list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            else:
                if words[1] not in _PLY_TYPES:
                    raise InputError(f"{path}: unknown PLY type {words[1]!r}")
                elements[-1]["props"].append((words[2], "scalar", _PLY_TYPES[words[1]], None))
        elif words[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _read_binary_element(buf: memoryview, offset: int, el: dict, endian: str, path: Path) -> tuple[dict, int]:
    props = el["props"]
    n = el["count"]
    if all(p[1] == "scalar" for p in props):
        dt = np.dtype([(p[0], endian + p[2]) for p in props])
        arr = np.frombuffer(buf, dtype=dt, count=n, offset=offset)
        return {p[0]: arr[p[0]] for p in props}, offset + n * dt.itemsize
    # Fast path: a single list property whose records all have the same length (triangle meshes).
    if len(props) == 1 and props[0][1] == "list" and n > 0:
        name, _, ct, it = props[0]
        count0 = int(np.frombuffer(buf, dtype=endian + ct, count=1, offset=offset)[0])
        dt = np.dtype([("n", endian + ct), ("v", endian + it, (count0,))])
        if offset + n * dt.itemsize <= len(buf):
            arr = np.frombuffer(buf, dtype=dt, count=n, offset=offset)
            if np.all(arr["n"] == count0):
                return {name: arr["v"].astype(np.int64)}, offset + n * dt.itemsize
    # General path (mixed or ragged lists): one record at a time.
    data: dict[str, list] = {p[0]: [] for p in props}
    for _ in range(n):
        for name, kind, t1, t2 in props:
            if kind == "scalar":
                v = np.frombuffer(buf, dtype=endian + t1, count=1, offset=offset)[0]
                offset += np.dtype(t1).itemsize
                data[name].append(v)
            else:
                c = int(np.frombuffer(buf, dtype=endian + t1, count=1, offset=offset)[0])
                offset += np.dtype(t1).itemsize
                v = np.frombuffer(buf, dtype=endian + t2, count=c, offset=offset)
                offset += c * np.dtype(t2).itemsize
                data[name].append(v)
    out = {}
    for name, kind, _, _ in props:
        out[name] = np.asarray(data[name]) if kind == "scalar" else data[name]
    return out, offset


def _read_ascii_elements(lines: list[bytes], elements: list[dict]) -> dict[str, dict]:
    result: dict[str, dict] = {}
    pos = 0
    for el in elements:
        props = el["props"]
        rows = lines[pos : pos + el["count"]]
        pos += el["count"]
        if all(p[1] == "scalar" for p in props):
            table = np.array([r.split() for r in rows], dtype=np.float64).reshape(len(rows), len(props))
            result[el["name"]] = {p[0]: table[:, i] for i, p in enumerate(props)}
        else:
            data: dict[str, list] = {p[0]: [] for p in props}
            for r in rows:
                vals = r.split()
                k = 0
                for name, kind, _, _ in props:
                    if kind == "scalar":
                        data[name].append(float(vals[k]))
                        k += 1
                    else:
                        c = int(vals[k])
                        data[name].append(np.array([float(v) for v in vals[k + 1 : k + 1 + c]]))
                        k += 1 + c
            result[el["name"]] = {
                name: (np.asarray(data[name]) if kind == "scalar" else data[name]) for name, kind, _, _ in props
            }
    return result


def _faces_to_triangles(faces: Any) -> np.ndarray:
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        polys = [faces]
    else:
        polys = [np.asarray(f, dtype=np.int64) for f in faces]
    tris = []
    for f in polys:
        f = np.asarray(f, dtype=np.int64)
        if f.ndim == 2:  # constant-size polygons, fanned in one go
            for k in range(1, f.shape[1] - 1):
                tris.append(np.stack([f[:, 0], f[:, k], f[:, k + 1]], axis=1))
        else:
            for k in range(1, len(f) - 1):
                tris.append(np.array([[f[0], f[k], f[k + 1]]]))
    return np.concatenate(tris, axis=0).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


def load_ply(path: str | Path) -> PlyMesh:
    """Read a PLY mesh or point cloud (ascii or binary) -> :class:`PlyMesh`.

    vertices float64[N, 3] from ``x, y, z``; normals from ``nx, ny, nz`` and colours from ``red, green, blue``
    when present; faces from ``vertex_indices`` (or ``vertex_index``), polygons triangulated as fans.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    with open(path, "rb") as f:
        fmt, elements = _parse_ply_header(f, path)
        body = f.read()
    if fmt == "ascii":
        lines = [ln for ln in body.splitlines() if ln.strip()]
        data = _read_ascii_elements(lines, elements)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        buf = memoryview(body)
        offset = 0
        data = {}
        for el in elements:
            try:
                data[el["name"]], offset = _read_binary_element(buf, offset, el, endian, path)
            except ValueError as exc:  # buffer too short
                raise InputError(f"{path}: truncated PLY data in element {el['name']!r} ({exc})") from exc
    vert = data.get("vertex")
    if vert is None or not all(k in vert for k in ("x", "y", "z")):
        raise InputError(f"{path}: PLY has no vertex x/y/z properties")
    vertices = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    normals = None
    if all(k in vert for k in ("nx", "ny", "nz")):
        normals = np.stack([vert["nx"], vert["ny"], vert["nz"]], axis=1).astype(np.float64)
    colors = None
    if all(k in vert for k in ("red", "green", "blue")):
        colors = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1).astype(np.uint8)
    faces = None
    face = data.get("face")
    if face is not None:
        key = "vertex_indices" if "vertex_indices" in face else ("vertex_index" if "vertex_index" in face else None)
        if key is not None:
            faces = _faces_to_triangles(face[key])
            if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
                raise InputError(f"{path}: face indices out of range")
    return PlyMesh(vertices=vertices, normals=normals, faces=faces, colors=colors)


# ------------------------------------------------------------------------------------------ symmetries


def _axis_angle_matrix(angle: float, axis: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit ``axis`` (Rodrigues), float64[3, 3]."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    c, s = math.cos(angle), math.sin(angle)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + s * Kx + (1.0 - c) * np.outer(a, a)


def _parsed_symmetries(model_info: dict) -> tuple[np.ndarray, list[dict]]:
    disc = model_info.get("symmetries_discrete", [])
    if disc is None:
        disc = []
    disc_arr = np.asarray(disc, dtype=np.float64).reshape(-1, 4, 4) if len(disc) else np.zeros((0, 4, 4))
    cont = []
    for c in model_info.get("symmetries_continuous", []) or []:
        cont.append(
            {
                "axis": np.asarray(c["axis"], dtype=np.float64).reshape(3),
                "offset": np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3),
            }
        )
    return disc_arr, cont


def symmetry_transformations(model_info: dict, max_sym_disc_step: float = 0.01) -> list[dict]:
    """The set of symmetry transformations of a model, as bop_toolkit ``misc.get_symmetry_transformations``.

    ``model_info`` is one entry of ``models_info.json`` (raw, or parsed by :func:`load_models_info`). Returns a list
    of ``{"R": float64[3, 3], "t": float64[3] mm}`` (model -> model). The identity comes first, then the discrete
    symmetries; continuous symmetries are discretised into ``n = ceil(pi / max_sym_disc_step)`` rotations by
    ``i * 2 pi / n``, ``i = 0..n-1``, about ``axis`` through ``offset`` (``t = offset - R offset``), and every
    discrete transform is composed with every continuous one (``R = R_c R_d``, ``t = R_c t_d + t_c``). This follows
    the current toolkit, whose continuous range starts at ``i = 0`` (older versions started at 1 and so left out the
    identity for continuously symmetric objects).
    """
    disc_arr, cont = _parsed_symmetries(model_info)
    trans_disc = [{"R": np.eye(3), "t": np.zeros(3)}]
    for S in disc_arr:
        trans_disc.append({"R": S[:3, :3].copy(), "t": S[:3, 3].copy()})
    trans_cont = []
    for c in cont:
        steps = int(math.ceil(math.pi / max_sym_disc_step))
        step = 2.0 * math.pi / steps
        for i in range(steps):
            R = _axis_angle_matrix(i * step, c["axis"])
            trans_cont.append({"R": R, "t": -R @ c["offset"] + c["offset"]})
    if not trans_cont:
        return trans_disc
    out = []
    for d in trans_disc:
        for c in trans_cont:
            out.append({"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]})
    return out


def symmetry_arrays(model_info: dict, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """:func:`symmetry_transformations` stacked: ``(R float64[S, 3, 3], t float64[S, 3])``."""
    trans = symmetry_transformations(model_info, max_sym_disc_step)
    return np.stack([s["R"] for s in trans]), np.stack([s["t"] for s in trans])
