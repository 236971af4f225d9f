"""Lazy reader of BOP scene-wise datasets (``docs/bop_datasets_format.md`` of the BOP toolkit).

Expected layout (only what is used must exist; everything is read on first access)::

    ROOT/models/obj_OBJID.ply + models_info.json      (models_eval/ is used when models/ is absent)
    ROOT/test_targets_bop19.json                       (optional)
    ROOT/camera.json                                   (optional, used only if scene_camera.json lacks an image)
    ROOT/SPLIT/SCENEID/scene_camera.json, scene_gt.json, scene_gt_info.json
    ROOT/SPLIT/SCENEID/{rgb|gray}/IMID.{png|jpg|tif}, depth/IMID.png,
                       mask/IMID_GTID.png, mask_visib/IMID_GTID.png

``SCENEID`` / ``IMID`` / ``GTID`` are 6-digit; ``GTID`` is the index in ``scene_gt.json[IMID]``. ``ROOT`` may
also be the split folder itself (``.../ycbv/test``). Images, depth and masks are never cached; the scene JSON
files are parsed once per scene, the models on first use.

:class:`InstanceRef` names one GT instance (scene, image, GT index, object); :meth:`BopDataset.view` loads it
as an :class:`~cogpose.data.views.RGBDView`. The data layer imports in one direction: ``views`` (and
``bop_io``) at the bottom, this reader above them, ``pairs`` on top.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cogpose.data import bop_io
from cogpose.data.validation import check_intrinsics
from cogpose.data.views import RGBDView, read_depth, read_mask, read_rgb
from cogpose.errors import InputError

__all__ = ["BopDataset", "InstanceRef", "TARGETS_FILE"]

TARGETS_FILE = "test_targets_bop19.json"
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class InstanceRef:
    """One object instance of a BOP dataset; ``gt_id`` is ``None`` for a query without GT."""

    scene_id: int
    im_id: int
    gt_id: int | None
    obj_id: int | None = None
    visib_fract: float | None = None

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.scene_id, self.im_id, -1 if self.gt_id is None else self.gt_id)

    def to_json(self) -> dict:
        d: dict[str, Any] = {"scene_id": self.scene_id, "im_id": self.im_id, "gt_id": self.gt_id, "obj_id": self.obj_id}
        if self.visib_fract is not None:
            d["visib_fract"] = round(float(self.visib_fract), 6)
        return d

    @classmethod
    def from_json(cls, d: Any, name: str, need_gt: bool = True) -> "InstanceRef":
        if not isinstance(d, dict):
            raise InputError(f"{name}: expected an object with scene_id, im_id, gt_id")
        try:
            scene_id, im_id = int(d["scene_id"]), int(d["im_id"])
        except KeyError as exc:
            raise InputError(f"{name}: {exc.args[0]} missing") from exc
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name}: scene_id / im_id must be integers ({exc})") from exc
        gt_id = d.get("gt_id")
        obj_id = d.get("obj_id")
        if gt_id is None and (need_gt or obj_id is None):
            raise InputError(f"{name}: gt_id missing" + ("" if need_gt else " (or give obj_id)"))
        vf = d.get("visib_fract")
        return cls(scene_id, im_id, None if gt_id is None else int(gt_id), None if obj_id is None else int(obj_id),
                   None if vf is None else float(vf))


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and p.name.isdigit() and ((p / "scene_gt.json").is_file() or (p / "scene_camera.json").is_file())


def _has_scenes(p: Path) -> bool:
    return p.is_dir() and any(_is_scene_dir(c) for c in p.iterdir())


class BopDataset:
    """A BOP dataset split read scene by scene.

    Args:
        root: dataset folder (holding ``models/`` and the split folders) or the split folder itself.
        split: split folder name (``test``, ``test_primesense``, ``train_pbr``, ...). ``None`` picks ``test`` if
            present, else the only / first split folder holding scenes.
        models: models folder name relative to the dataset folder (``models`` or ``models_eval``).
    """

    def __init__(self, root: str | Path, split: str | None = None, models: str | None = None):
        root = Path(root)
        if not root.is_dir():
            raise InputError(f"{root}: BOP dataset folder not found")
        if split is None and _has_scenes(root) and not any(_has_scenes(c) for c in root.iterdir() if c.is_dir()):
            self.root, self.split = root.parent, root.name
        else:
            self.root = root
            if split is None:
                splits = sorted(c.name for c in root.iterdir() if _has_scenes(c))
                if not splits:
                    raise InputError(f"{root}: no BOP split folder with scenes (SPLIT/SCENEID/scene_gt.json) found")
                split = "test" if "test" in splits else next((s for s in splits if s.startswith("test")), splits[0])
            self.split = split
        self.split_dir = self.root / self.split
        if not self.split_dir.is_dir():
            raise InputError(f"{self.split_dir}: split folder not found")
        if models is None:
            models = "models" if (self.root / "models").is_dir() else "models_eval"
        self.models_dir = self.root / models
        self._scene_ids = sorted(int(c.name) for c in self.split_dir.iterdir() if _is_scene_dir(c))
        if not self._scene_ids:
            raise InputError(f"{self.split_dir}: no scene folders found")
        self._scene_cache: dict[tuple[int, str], Any] = {}
        self._models_info: dict[int, dict] | None = None
        self._meshes: dict[int, bop_io.PlyMesh] = {}
        self._global_camera: dict | None = None

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r}, split={self.split!r}, scenes={len(self._scene_ids)})"

    # ------------------------------------------------------------------ scene files
    @property
    def scene_ids(self) -> list[int]:
        """Sorted scene ids of the split."""
        return list(self._scene_ids)

    def scene_dir(self, scene_id: int) -> Path:
        d = self.split_dir / f"{int(scene_id):06d}"
        if not d.is_dir():
            raise InputError(f"{d}: scene {scene_id} not found in {self.split_dir}")
        return d

    def _scene_json(self, scene_id: int, kind: str) -> dict:
        key = (int(scene_id), kind)
        if key not in self._scene_cache:
            path = self.scene_dir(scene_id) / f"scene_{kind}.json"
            if kind == "gt_info" and not path.is_file():
                self._scene_cache[key] = {}
            elif kind == "camera" and not path.is_file():
                self._scene_cache[key] = {}
            else:
                loader = {"gt": bop_io.load_scene_gt, "camera": bop_io.load_scene_camera, "gt_info": bop_io.load_scene_gt_info}[kind]
                self._scene_cache[key] = loader(path)
        return self._scene_cache[key]

    def image_ids(self, scene_id: int) -> list[int]:
        """Sorted image ids of a scene (those annotated in ``scene_gt.json``, else ``scene_camera.json``)."""
        gt_path = self.scene_dir(scene_id) / "scene_gt.json"
        src = self._scene_json(scene_id, "gt") if gt_path.is_file() else self._scene_json(scene_id, "camera")
        return sorted(src)

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float]:
        """``(K float64 [3, 3], depth_scale)`` of an image (``depth_mm = png * depth_scale``)."""
        cams = self._scene_json(scene_id, "camera")
        where = self.scene_dir(scene_id) / "scene_camera.json"
        if int(im_id) in cams:
            cam = cams[int(im_id)]
            K, s = cam["K"], float(cam["depth_scale"])
        else:
            g = self._dataset_camera()
            if g is None:
                raise InputError(f"{where}: no camera for image {im_id}")
            K, s = g["K"], g["depth_scale"]
        return check_intrinsics(K, f"{where}: image {im_id} cam_K"), s

    def _dataset_camera(self) -> dict | None:
        if self._global_camera is None:
            path = self.root / "camera.json"
            if not path.is_file():
                return None
            c = bop_io.load_json(path)
            try:
                K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
            except KeyError as exc:
                raise InputError(f"{path}: missing {exc.args[0]}") from exc
            self._global_camera = {"K": K, "depth_scale": float(c.get("depth_scale", 1.0))}
        return self._global_camera

    def gt(self, scene_id: int, im_id: int) -> list[dict]:
        """GT instances of an image: ``[{"gt_id", "obj_id", "R" float64[3, 3], "t" float64[3] mm}, ...]``."""
        gts = self._scene_json(scene_id, "gt")
        if int(im_id) not in gts:
            raise InputError(f"{self.scene_dir(scene_id) / 'scene_gt.json'}: no image {im_id}")
        return [{"gt_id": i, **g} for i, g in enumerate(gts[int(im_id)])]

    def gt_info(self, scene_id: int, im_id: int) -> list[dict]:
        """``scene_gt_info.json`` entries of an image in ``gt_id`` order (empty list when the file is absent)."""
        return list(self._scene_json(scene_id, "gt_info").get(int(im_id), []))

    def _gt_entry(self, scene_id: int, im_id: int, gt_id: int) -> dict:
        gts = self.gt(scene_id, im_id)
        if not 0 <= int(gt_id) < len(gts):
            raise InputError(f"{self.scene_dir(scene_id) / 'scene_gt.json'}: image {im_id} has no gt_id {gt_id} ({len(gts)} instances)")
        return gts[int(gt_id)]

    def pose(self, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """GT model -> camera transform ``T_cam_model float64 [4, 4]`` (mm) of one instance."""
        g = self._gt_entry(scene_id, im_id, gt_id)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = g["R"], g["t"]
        return T

    def visib_fract(self, scene_id: int, im_id: int, gt_id: int) -> float | None:
        info = self.gt_info(scene_id, im_id)
        if int(gt_id) < len(info) and "visib_fract" in info[int(gt_id)]:
            return float(info[int(gt_id)]["visib_fract"])
        return None

    def instances_in_image(self, scene_id: int, im_id: int) -> list[InstanceRef]:
        """All GT instances of an image as :class:`~cogpose.data.pairs.InstanceRef` (with ``visib_fract``)."""
        info = self.gt_info(scene_id, im_id)
        out = []
        for g in self.gt(scene_id, im_id):
            i = g["gt_id"]
            vf = float(info[i]["visib_fract"]) if i < len(info) and "visib_fract" in info[i] else None
            out.append(InstanceRef(int(scene_id), int(im_id), i, int(g["obj_id"]), vf))
        return out

    def instances(self, min_visib: float = 0.0, obj_id: int | None = None) -> list[InstanceRef]:
        """Every GT instance of the split with ``visib_fract >= min_visib`` (unknown visibility passes)."""
        out = []
        for s in self._scene_ids:
            if not (self.scene_dir(s) / "scene_gt.json").is_file():
                continue
            for im in self.image_ids(s):
                for inst in self.instances_in_image(s, im):
                    if obj_id is not None and inst.obj_id != int(obj_id):
                        continue
                    if inst.visib_fract is None or inst.visib_fract >= min_visib:
                        out.append(inst)
        return out

    # ------------------------------------------------------------------ image files
    def rgb_path(self, scene_id: int, im_id: int) -> Path | None:
        """Path of the colour (``rgb/``) or gray (``gray/``) image, ``None`` if absent."""
        d = self.scene_dir(scene_id)
        for sub in ("rgb", "gray"):
            for ext in _IMAGE_EXTS:
                p = d / sub / f"{int(im_id):06d}{ext}"
                if p.is_file():
                    return p
        return None

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        return self.scene_dir(scene_id) / "depth" / f"{int(im_id):06d}.png"

    def mask_path(self, scene_id: int, im_id: int, gt_id: int, visib: bool = True) -> Path:
        return self.scene_dir(scene_id) / ("mask_visib" if visib else "mask") / f"{int(im_id):06d}_{int(gt_id):06d}.png"

    def has_files(self, scene_id: int, im_id: int, gt_id: int | None = None, mask: str = "visib") -> bool:
        """True when rgb, depth (and the instance mask, if ``gt_id`` is given) exist on disk."""
        if self.rgb_path(scene_id, im_id) is None or not self.depth_path(scene_id, im_id).is_file():
            return False
        return gt_id is None or self.mask_path(scene_id, im_id, gt_id, visib=(mask == "visib")).is_file()

    def load_rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """``uint8 [H, W, 3]`` (gray images are replicated to 3 channels)."""
        p = self.rgb_path(scene_id, im_id)
        if p is None:
            raise InputError(f"{self.scene_dir(scene_id) / 'rgb' / f'{int(im_id):06d}.png'}: file not found (nor in gray/)")
        return read_rgb(p)

    def load_depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """``float32 [H, W]`` depth in mm (0 = missing)."""
        _, s = self.camera(scene_id, im_id)
        return read_depth(self.depth_path(scene_id, im_id), s)

    def load_mask(self, scene_id: int, im_id: int, gt_id: int, visib: bool = True) -> np.ndarray:
        """``bool [H, W]`` instance mask (``mask_visib/`` by default, ``mask/`` with ``visib=False``)."""
        self._gt_entry(scene_id, im_id, gt_id)
        return read_mask(self.mask_path(scene_id, im_id, gt_id, visib))

    def view(
        self,
        scene_id: int,
        im_id: int,
        gt_id: int,
        mask: "str | np.ndarray" = "visib",
        validate: bool = True,
    ) -> RGBDView:
        """One GT instance as an :class:`RGBDView` with its GT pose.

        ``mask``: ``"visib"`` (``mask_visib/``), ``"full"`` (``mask/``) or a ``bool [H, W]`` array such as a
        detector's mask. ``validate=False`` skips the minimum-points check (for statistics over all instances).
        """
        g = self._gt_entry(scene_id, im_id, gt_id)
        K, _ = self.camera(scene_id, im_id)
        rgb = self.load_rgb(scene_id, im_id)
        depth = self.load_depth(scene_id, im_id)
        sources = {"rgb": str(self.rgb_path(scene_id, im_id)), "depth": str(self.depth_path(scene_id, im_id)),
                   "K": f"{self.scene_dir(scene_id) / 'scene_camera.json'}: image {im_id} cam_K",
                   "pose": f"{self.scene_dir(scene_id) / 'scene_gt.json'}: image {im_id} gt {gt_id}"}
        if isinstance(mask, str):
            if mask not in ("visib", "full"):
                raise InputError(f"mask: expected 'visib', 'full' or a bool array, got {mask!r}")
            m = self.load_mask(scene_id, im_id, gt_id, visib=(mask == "visib"))
            sources["mask"] = str(self.mask_path(scene_id, im_id, gt_id, visib=(mask == "visib")))
        else:
            m = np.asarray(mask).astype(bool)
            sources["mask"] = "mask"
        v = RGBDView(rgb=rgb, depth=depth, K=K, mask=m, pose=self.pose(scene_id, im_id, gt_id), obj_id=int(g["obj_id"]),
                     scene_id=int(scene_id), im_id=int(im_id), gt_id=int(gt_id),
                     name=f"{self.root.name}/{self.split}/{int(scene_id):06d}/{int(im_id):06d}_{int(gt_id):06d}", sources=sources)
        return v.validate() if validate else v

    def points(self, scene_id: int, im_id: int, gt_id: int, mask: str = "visib") -> tuple[np.ndarray, np.ndarray]:
        """Back-projected masked depth of one instance without reading the colour image.

        Returns ``(points float32 [N, 3] mm in the camera frame, uv int64 [N, 2])``.
        """
        from cogpose.geometry.pointcloud import backproject

        K, _ = self.camera(scene_id, im_id)
        m = self.load_mask(scene_id, im_id, gt_id, visib=(mask == "visib"))
        depth = self.load_depth(scene_id, im_id)
        if m.shape != depth.shape:
            raise InputError(f"{self.mask_path(scene_id, im_id, gt_id, mask == 'visib')}: mask size differs from {self.depth_path(scene_id, im_id)}")
        pts, uv = backproject(depth, K, m)
        return np.asarray(pts, dtype=np.float32), np.asarray(uv, dtype=np.int64)

    # ------------------------------------------------------------------ models, targets
    @property
    def models_info(self) -> dict[int, dict]:
        """``{obj_id: info}`` from ``models_info.json`` (diameter in mm, symmetries parsed, see bop_io)."""
        if self._models_info is None:
            self._models_info = bop_io.load_models_info(self.models_dir / "models_info.json")
        return self._models_info

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def model_path(self, obj_id: int) -> Path:
        p = self.models_dir / f"obj_{int(obj_id):06d}.ply"
        if not p.is_file():
            raise InputError(f"{p}: model of object {obj_id} not found")
        return p

    def model(self, obj_id: int) -> "bop_io.PlyMesh":
        """The object's mesh (cached), vertices in mm in the model frame."""
        if int(obj_id) not in self._meshes:
            self._meshes[int(obj_id)] = bop_io.load_ply(self.model_path(obj_id))
        return self._meshes[int(obj_id)]

    def model_points(self, obj_id: int) -> np.ndarray:
        """Model vertices ``float64 [N, 3]`` (mm)."""
        return self.model(obj_id).vertices

    def diameter(self, obj_id: int) -> float:
        info = self.models_info.get(int(obj_id))
        if info is None:
            raise InputError(f"{self.models_dir / 'models_info.json'}: no entry for object {obj_id}")
        return float(info["diameter"])

    def symmetries(self, obj_id: int, max_sym_disc_step: float = 0.01) -> list[dict]:
        """Symmetry transformations ``[{"R", "t"}]`` of an object (identity first), as the BOP toolkit."""
        return bop_io.symmetry_transformations(self.models_info[int(obj_id)], max_sym_disc_step)

    @property
    def targets_path(self) -> Path:
        return self.root / TARGETS_FILE

    def has_targets(self) -> bool:
        return self.targets_path.is_file()

    def targets(self, restrict_to_split: bool = True) -> list[dict]:
        """``test_targets_bop19.json`` as ``[{"scene_id", "im_id", "obj_id", "inst_count"}]``.

        With ``restrict_to_split`` only targets whose scene and image are annotated in this split are kept.
        """
        tg = bop_io.load_targets(self.targets_path)
        if not restrict_to_split:
            return tg
        out = []
        for t in tg:
            if t["scene_id"] in self._scene_ids and t["im_id"] in self._scene_json(t["scene_id"], "gt"):
                out.append(t)
        return out
