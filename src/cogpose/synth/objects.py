"""Renderable objects: a triangle mesh in millimetres plus a surface colour model.

A :class:`SynthObject` holds ``vertices [V, 3]`` (float32, mm, the object's own model frame), ``faces [F, 3]``
(int32), smooth ``vertex_normals [V, 3]`` computed on the *position-welded* mesh (so UV seams do not show), and
one colour model:

* ``texture`` - per-corner UVs ``[F, 3, 2]`` and an RGB texture ``[h, w, 3]`` (float 0..1, OBJ/glTF convention
  ``v = 0`` at the bottom row), sampled bilinearly with wrap-around;
* ``vertex`` - per-vertex colours ``[V, 3]`` interpolated barycentrically (BOP PLY models);
* ``solid`` - a :class:`SolidTexture`, a procedural 3D texture evaluated at model-frame surface points;
* ``uniform`` - one colour.

Mesh folders are read with trimesh (``load_mesh_folder``); units are converted to mm by ``--mesh-units`` or
automatically from the bounding-box diagonal (:func:`auto_unit_scale`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from cogpose.errors import InputError

__all__ = [
    "SolidTexture",
    "SynthObject",
    "MeshEntry",
    "welded_vertex_normals",
    "auto_unit_scale",
    "UNIT_SCALES",
    "split_of",
    "discover_meshes",
    "load_mesh_entry",
    "read_exclude_list",
]

#: file suffixes looked for in a mesh folder, by preference when one folder holds several
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl", ".dae")
#: trailing path parts that carry no object identity (GSO ``<name>/meshes/model.obj``,
#: ShapeNet ``<synset>/<id>/models/model_normalized.obj``, YCB ``<name>/google_16k/textured.obj``)
_GENERIC_PARTS = {
    "model", "models", "mesh", "meshes", "textured", "textured_simple", "model_normalized", "google_16k",
    "google_64k", "google_512k", "poisson", "tsdf", "nontextured",
}
UNIT_SCALES = {"m": 1000.0, "cm": 10.0, "mm": 1.0}


# --------------------------------------------------------------------------------------------- colour models
@dataclass
class SolidTexture:
    """Procedural 3D ("solid") texture: colour as a function of a surface point ``p [N, 3]`` (mm).

    ``kind`` in ``uniform | stripes | checker | noise | dots``; ``palette [k, 3]`` floats in 0..1;
    ``dirs [m, 3]``, ``freqs [m]`` (1/mm), ``phases [m]`` parametrise stripes / noise; ``cell`` (mm) the checker or
    dot lattice size; ``speckle`` the amplitude of a fine high-frequency variation that gives every surface some
    texture to match on.
    """

    kind: str
    palette: np.ndarray
    dirs: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    freqs: np.ndarray = field(default_factory=lambda: np.ones(1))
    phases: np.ndarray = field(default_factory=lambda: np.zeros(1))
    cell: float = 10.0
    speckle: float = 0.0
    speckle_freq: float = 0.5

    def evaluate(self, p: np.ndarray) -> np.ndarray:
        """Colours ``[N, 3]`` (float32, 0..1) at points ``p [N, 3]``."""
        p = np.asarray(p, dtype=np.float64)
        pal = np.asarray(self.palette, dtype=np.float64)
        k = len(pal)
        if self.kind == "uniform" or k == 1:
            col = np.broadcast_to(pal[0], (len(p), 3)).copy()
        elif self.kind == "stripes":
            s = p @ self.dirs[0] * self.freqs[0] + self.phases[0]
            col = pal[np.floor(s).astype(np.int64) % k]
        elif self.kind == "checker":
            idx = np.floor(p / self.cell).astype(np.int64).sum(axis=1)
            col = pal[idx % k]
        elif self.kind == "noise":
            # sum of random plane waves -> a smooth scalar field in [0, 1] -> piecewise-linear palette ramp
            s = np.sin(p @ (self.dirs * self.freqs[:, None]).T + self.phases).mean(axis=1)
            s = np.clip(0.5 + s * 1.2, 0.0, 1.0) * (k - 1)
            i0 = np.clip(np.floor(s).astype(np.int64), 0, k - 2)
            a = (s - i0)[:, None]
            col = pal[i0] * (1 - a) + pal[i0 + 1] * a
        elif self.kind == "dots":
            f = p / self.cell
            d = np.linalg.norm(f - np.round(f), axis=1)
            col = np.where((d < 0.32)[:, None], pal[1], pal[0])
        else:  # pragma: no cover - specs are produced by code
            raise ValueError(f"unknown solid texture kind {self.kind!r}")
        if self.speckle > 0:
            h = np.sin(p @ np.array([12.9898, 78.233, 37.719]) * self.speckle_freq) * 43758.5453
            col = col * (1.0 - self.speckle * (h - np.floor(h)))[:, None]
        return np.clip(col, 0.0, 1.0).astype(np.float32)


@dataclass
class SynthObject:
    """A renderable object in millimetres. See the module docstring for the colour models."""

    name: str
    obj_id: int
    vertices: np.ndarray  # [V, 3] float32 mm
    faces: np.ndarray  # [F, 3] int32
    vertex_normals: np.ndarray  # [V, 3] float32
    colour_kind: str = "uniform"
    uniform_colour: np.ndarray = field(default_factory=lambda: np.array([0.6, 0.6, 0.6], np.float32))
    vertex_colours: np.ndarray | None = None  # [V, 3]
    corner_uv: np.ndarray | None = None  # [F, 3, 2]
    texture: np.ndarray | None = None  # [h, w, 3] float32 0..1
    solid: SolidTexture | None = None
    source: str = ""
    scale_to_mm: float = 1.0

    @property
    def diameter(self) -> float:
        """Approximate diameter (mm): the bounding-box diagonal (upper bound of the vertex diameter)."""
        v = self.vertices
        return float(np.linalg.norm(v.max(0) - v.min(0)))

    def albedo(self, prim_ids: np.ndarray, bary: np.ndarray, points_model: np.ndarray) -> np.ndarray:
        """Surface colour at ray hits.

        Args:
            prim_ids: ``[N]`` triangle indices; bary: ``[N, 2]`` Open3D barycentrics ``(b1, b2)`` with
                ``p = (1 - b1 - b2) v0 + b1 v1 + b2 v2``; points_model: ``[N, 3]`` hit points in the model frame.
        Returns:
            ``[N, 3]`` float32 colours in 0..1.
        """
        n = len(prim_ids)
        if n == 0:
            return np.zeros((0, 3), np.float32)
        w = np.concatenate([1.0 - bary.sum(1, keepdims=True), bary], axis=1)  # [N, 3]
        if self.colour_kind == "texture" and self.corner_uv is not None and self.texture is not None:
            uv = (self.corner_uv[prim_ids] * w[:, :, None]).sum(1)  # [N, 2]
            return sample_texture(self.texture, uv)
        if self.colour_kind == "vertex" and self.vertex_colours is not None:
            corners = self.vertex_colours[self.faces[prim_ids]]  # [N, 3, 3]
            return (corners * w[:, :, None]).sum(1).astype(np.float32)
        if self.colour_kind == "solid" and self.solid is not None:
            return self.solid.evaluate(points_model)
        return np.broadcast_to(self.uniform_colour.astype(np.float32), (n, 3)).copy()

    def interpolated_normals(self, prim_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Smooth model-frame normals ``[N, 3]`` at ray hits (barycentric interpolation of vertex normals)."""
        w = np.concatenate([1.0 - bary.sum(1, keepdims=True), bary], axis=1)
        n = (self.vertex_normals[self.faces[prim_ids]] * w[:, :, None]).sum(1)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture lookup. ``tex [h, w, 3]``, ``uv [N, 2]`` (v = 0 at the bottom) -> ``[N, 3]``."""
    h, w = tex.shape[:2]
    uv = np.nan_to_num(np.asarray(uv, dtype=np.float64))
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - (uv[:, 1] % 1.0)) * h - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    ax = (x - x0)[:, None]
    ay = (y - y0)[:, None]
    x0w, x1w = x0 % w, (x0 + 1) % w
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    c = (
        tex[y0c, x0w] * (1 - ax) * (1 - ay)
        + tex[y0c, x1w] * ax * (1 - ay)
        + tex[y1c, x0w] * (1 - ax) * ay
        + tex[y1c, x1w] * ax * ay
    )
    return c.astype(np.float32)


def welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted smooth vertex normals ``[V, 3]``, averaged over vertices that share a position.

    Loaders split vertices at UV seams; averaging per welded position keeps the shading seamless.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    scale = max(float(np.abs(v).max()) if len(v) else 1.0, 1e-9)
    key = np.round(v / (scale * 1e-6)).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted face normals
    acc = np.zeros((inv.max() + 1 if len(inv) else 0, 3))
    for c in range(3):
        np.add.at(acc, inv[f[:, c]], fn)
    n = acc[inv]
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-20, n / np.maximum(norm, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


# --------------------------------------------------------------------------------------------- mesh folders
def auto_unit_scale(vertices: np.ndarray) -> float:
    """Factor to millimetres guessed from the bounding-box diagonal ``d`` of ``vertices [V, 3]``.

    ``d <= 3`` -> metres (x1000: everyday objects are 2 cm .. 2 m; ShapeNet's unit-normalised models land here,
    use ``--mesh-scale 0.1`` for MegaPose's ShapeNet scaling); ``3 < d < 30`` -> centimetres (x10);
    ``d >= 30`` -> already mm.
    """
    v = np.asarray(vertices, dtype=np.float64)
    d = float(np.linalg.norm(v.max(0) - v.min(0)))
    if d <= 3.0:
        return 1000.0
    if d < 30.0:
        return 10.0
    return 1.0


def split_of(name: str, val_percent: float = 10.0) -> str:
    """Deterministic per-object hold-out: ``"val"`` if ``sha1(name)`` mod 10000 < ``val_percent * 100``.

    The split depends only on the object name, so a ``--split val`` generation never shows an object of any
    ``--split train`` generation (with the same ``val_percent``).
    """
    h = int(hashlib.sha1(name.encode("utf-8")).hexdigest()[:8], 16) % 10000
    return "val" if h < val_percent * 100 else "train"


@dataclass
class MeshEntry:
    """One mesh file found in a folder: stable ``name`` (used for ids, splits, exclusion) and ``path``."""

    name: str
    path: Path


def _entry_name(rel: Path) -> str:
    parts = list(rel.with_suffix("").parts)
    while len(parts) > 1 and parts[-1].lower() in _GENERIC_PARTS:
        parts.pop()
    return "/".join(parts)


def discover_meshes(root: str | Path) -> list[MeshEntry]:
    """Find the meshes under ``root`` (recursively), one per object, sorted by name.

    Uses ``manifest.json`` (a list of ``{"name", "path"}``) when present, else every file with a suffix in
    :data:`MESH_SUFFIXES`; names drop generic trailing parts (``meshes/model.obj`` -> the folder name), and
    when several files map to the same name the preferred suffix / a textured file wins.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"meshes: {root} is not a directory (or use 'procedural')")
    manifest = root / "manifest.json"
    if manifest.is_file():
        try:
            items = json.loads(manifest.read_text())
            entries = [MeshEntry(str(it["name"]), root / it["path"]) for it in items]
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{manifest}: expected a JSON list of {{'name', 'path'}} ({exc})") from exc
        missing = [str(e.path) for e in entries if not e.path.is_file()]
        if missing:
            raise InputError(f"{manifest}: listed mesh files are missing: {missing[:3]}")
        return sorted(entries, key=lambda e: e.name)
    best: dict[str, tuple[tuple, Path]] = {}
    import os

    files = []
    for dirpath, _dirs, fnames in os.walk(root, followlinks=True):  # symlinked object folders are common
        files += [Path(dirpath) / f for f in fnames if Path(f).suffix.lower() in MESH_SUFFIXES]
    for p in sorted(files):
        rel = p.relative_to(root)
        name = _entry_name(rel)
        rank = (MESH_SUFFIXES.index(p.suffix.lower()), "nontextured" in p.stem.lower(), len(rel.parts), str(rel))
        if name not in best or rank < best[name][0]:
            best[name] = (rank, p)
    if not best:
        raise InputError(f"meshes: no mesh files ({', '.join(MESH_SUFFIXES)}) found under {root}")
    return [MeshEntry(n, best[n][1]) for n in sorted(best)]


def read_exclude_list(path: str | Path | None) -> set[str]:
    """Names to exclude, one per line (``#`` starts a comment); matched against mesh names and their last part."""
    if path is None:
        return set()
    p = Path(path)
    if not p.is_file():
        raise InputError(f"exclude_list: file {p} does not exist")
    out = set()
    for line in p.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.add(line)
    return out


def _material_image(material) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(texture [h, w, 3] float or None, base colour [3] float or None) of a trimesh material."""
    img = None
    base = None
    for attr in ("image", "baseColorTexture"):
        im = getattr(material, attr, None)
        if im is not None:
            img = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
            break
    for attr in ("baseColorFactor", "diffuse", "main_color"):
        c = getattr(material, attr, None)
        if c is not None:
            c = np.asarray(c, dtype=np.float64).reshape(-1)
            if c.size >= 3:
                base = (c[:3] / (255.0 if c.max() > 1.0 else 1.0)).astype(np.float32)
                break
    return img, base


def load_mesh_entry(
    entry: MeshEntry, obj_id: int, units: str = "auto", extra_scale: float = 1.0
) -> SynthObject:
    """Load one mesh with trimesh, scale it to mm and pick its colour model (texture > vertex > face > uniform).

    Args:
        units: ``"auto"`` (:func:`auto_unit_scale`), ``"m"``, ``"cm"`` or ``"mm"``; extra_scale multiplies on
            top (e.g. 0.1 for ShapeNet as MegaPose does).
    """
    import trimesh

    try:
        mesh = trimesh.load(str(entry.path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"{entry.path}: trimesh cannot load this mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{entry.path}: no triangles in this mesh")
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if units == "auto":
        scale = auto_unit_scale(verts)
    elif units in UNIT_SCALES:
        scale = UNIT_SCALES[units]
    else:
        raise InputError(f"mesh_units: expected auto, m, cm or mm, got {units!r}")
    scale *= float(extra_scale)
    verts = verts * scale
    obj = SynthObject(
        name=entry.name,
        obj_id=int(obj_id),
        vertices=verts.astype(np.float32),
        faces=faces.astype(np.int32),
        vertex_normals=welded_vertex_normals(verts, faces),
        source=str(entry.path),
        scale_to_mm=scale,
    )
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        img, base = _material_image(visual.material)
        uv = getattr(visual, "uv", None)
        if img is not None and uv is not None and len(uv) == len(verts):
            obj.colour_kind = "texture"
            obj.texture = img * (base if base is not None else 1.0)
            obj.corner_uv = np.asarray(uv, dtype=np.float32)[faces]
        elif base is not None:
            obj.uniform_colour = base
    elif kind == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        obj.colour_kind = "vertex"
        obj.vertex_colours = vc
    elif kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
        # face colours -> split per-face vertices would change topology; spread to vertices by averaging
        acc = np.zeros((len(verts), 3))
        cnt = np.zeros(len(verts))
        for c in range(3):
            np.add.at(acc, faces[:, c], fc)
            np.add.at(cnt, faces[:, c], 1)
        obj.colour_kind = "vertex"
        obj.vertex_colours = (acc / np.maximum(cnt, 1)[:, None]).astype(np.float32)
    return obj


def iter_names(entries: Iterable[MeshEntry]) -> list[str]:
    return [e.name for e in entries]
