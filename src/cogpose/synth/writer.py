"""BOP-webdataset shard writer and the resumable, deterministic generator behind ``cogpose synth``.

Output folder::

    OUT/
      synth_config.json      the generation parameters (a rerun must use the same ones)
      objects.json           {obj_id: {name, source, scale_to_mm, diameter_mm, split}} of the object pool
      models/obj_XXXXXX.ply  procedural objects in mm (BOP-style models; mesh folders are referenced instead)
      models_info.json       BOP-style diameter / bounding boxes (mm) (mesh folders: the objects used so far)
      shard-000000.tar ...   BOP-webdataset shards (format: /work/shared/reference/bop_webdataset_format.md)
      key_to_shard.json      {"KEY": shard index}

Each shard member group ``KEY`` = ``{shard:06d}_{image:06d}`` holds ``KEY.rgb.jpg`` (or ``.png``),
``KEY.depth.png`` (uint16, ``depth_mm = value * depth_scale``), ``KEY.camera.json`` (``cam_K``, ``depth_scale``,
``cam_R_w2c``, ``cam_t_w2c`` in mm), ``KEY.gt.json`` (``obj_id``, ``cam_R_m2c``, ``cam_t_m2c`` mm),
``KEY.gt_info.json``, ``KEY.mask.json`` (full silhouettes) and ``KEY.mask_visib.json`` (visible parts; with
``mask_noise`` > 0 some are perturbed like a segmenter's output, ``gt_info`` is always from the exact masks),
masks as compressed COCO RLE keyed by the instance index.

Determinism and resuming: image ``i`` is a pure function of ``(seed, i)`` and the parameters; shard ``s`` holds
images ``[s * K, (s + 1) * K)`` and is written atomically (a temporary file, then renamed), so finished shards
are kept and a rerun only produces the missing ones - byte-identical to a fresh run (fixed tar metadata).

Object pool and hold-out: with ``split="train"`` / ``"val"`` only objects whose name hash falls in that split
(:func:`cogpose.synth.objects.split_of`, ``val_percent`` of the names go to val) are used, as targets and as
distractors; ``"all"`` uses every object. Image ``i``'s target is pool object ``perm[(i // V) % L]`` (``V`` =
``views_per_object``, ``perm`` a seeded permutation), so each object is seen from ``V`` random viewpoints in
consecutive images (same shard), which is what the pair reader needs. With ``views_per_scene`` ``S`` > 1,
each run of ``S`` consecutive images shows one static layout (target resting pose, distractors, table) from
``S`` independent cameras (:func:`cogpose.synth.scene.sample_scene`'s ``layout_rng``, seeded by ``i // S``):
their relative rotations cover 0-180 deg, while independently posed views are nearly all far apart. With
``camera_step_deg`` > 0 those ``S`` cameras are instead the frames of one camera path (``camera_step_deg`` of
azimuth per frame: a hand-held capture, e.g. the unlabeled videos of ``cogpose adapt``).
"""

from __future__ import annotations

import io
import json
import math
import tarfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import BinaryIO, Iterable

import numpy as np

from cogpose.errors import InputError
from cogpose.io import atomic_write_bytes

__all__ = ["SynthConfig", "ObjectLibrary", "render_image", "encode_sample", "write_tar", "generate", "shard_name"]

FORMAT_VERSION = 1


@dataclass
class SynthConfig:
    """Parameters of a synthetic generation (all of them except ``out`` are stored in ``synth_config.json``)."""

    out: str = "synth_out"
    meshes: str = "procedural"
    num_images: int = 200
    views_per_object: int = 4
    views_per_scene: int = 1
    camera_step_deg: float = 0.0
    seed: int = 0
    images_per_shard: int = 100
    width: int = 640
    height: int = 480
    split: str = "train"
    val_percent: float = 10.0
    exclude_list: str | None = None
    mesh_units: str = "auto"
    mesh_scale: float = 1.0
    min_pool: int = 16
    max_distractors: int = 4
    occluder_prob: float = 0.5
    elevation_deg: tuple[float, float] = (10.0, 80.0)
    depth_noise: float = 1.0
    mask_noise: float = 0.5
    colour_jitter: float = 1.0
    image_format: str = "jpg"
    jpeg_quality: int = 92
    depth_scale: float = 0.1

    def validate(self) -> None:
        checks = [
            (self.num_images >= 1, "--num-images: must be >= 1"),
            (self.views_per_object >= 1, "--views-per-object: must be >= 1"),
            (self.views_per_scene >= 1 and self.views_per_object % self.views_per_scene == 0,
             f"--views-per-scene: must be >= 1 and divide --views-per-object ({self.views_per_object}), "
             f"got {self.views_per_scene}"),
            (self.camera_step_deg >= 0, f"--camera-step: must be >= 0 deg, got {self.camera_step_deg}"),
            (self.camera_step_deg == 0 or self.views_per_scene > 1,
             "--camera-step: needs --views-per-scene > 1 (the views of a layout are the frames of the path)"),
            (self.images_per_shard >= 1, "--images-per-shard: must be >= 1"),
            (self.width >= 16 and self.height >= 16, "--width/--height: must be >= 16 pixels"),
            (self.split in ("train", "val", "all"), f"--split: expected train, val or all, got {self.split!r}"),
            (0 <= self.val_percent <= 100, "--val-percent: must be in [0, 100]"),
            (self.mesh_units in ("auto", "m", "cm", "mm"), f"--mesh-units: expected auto, m, cm or mm, got {self.mesh_units!r}"),
            (self.mesh_scale > 0, "--mesh-scale: must be > 0"),
            (self.image_format in ("jpg", "png"), f"--image-format: expected jpg or png, got {self.image_format!r}"),
            (self.depth_scale > 0, "--depth-scale: must be > 0"),
            (len(self.elevation_deg) == 2 and 0 <= self.elevation_deg[0] <= self.elevation_deg[1] <= 89,
             f"--elevation: expected LO,HI with 0 <= LO <= HI <= 89 deg, got {self.elevation_deg}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise InputError(msg)

    def params(self) -> dict:
        d = asdict(self)
        d.pop("out")
        if d["exclude_list"] is not None:
            d["exclude_list"] = str(Path(d["exclude_list"]).resolve())
        if d["meshes"] != "procedural":
            d["meshes"] = str(Path(d["meshes"]).resolve())
        d["format_version"] = FORMAT_VERSION
        if d["views_per_scene"] == 1:  # generations written before the option existed stay resumable
            d.pop("views_per_scene")
        if d["camera_step_deg"] == 0:  # likewise
            d.pop("camera_step_deg")
        d["elevation_deg"] = [float(x) for x in d["elevation_deg"]]
        if d["elevation_deg"] == [10.0, 80.0]:  # likewise
            d.pop("elevation_deg")
        return d


def shard_name(s: int) -> str:
    return f"shard-{s:06d}.tar"


# ------------------------------------------------------------------------------------------------ objects
class ObjectLibrary:
    """The object pool of a generation: procedural objects or a mesh folder, filtered by split / exclusions.

    ``obj_id`` is stable for a given source: procedural object ``k`` has id ``k + 1``; a mesh folder's objects
    are numbered by their position in the sorted list of all discovered names (before filtering), from 1.
    """

    def __init__(self, conf: SynthConfig):
        from cogpose.synth.objects import discover_meshes, read_exclude_list, split_of
        from cogpose.synth.procedural import procedural_name

        self.conf = conf
        excluded = read_exclude_list(conf.exclude_list)

        def keep(name: str) -> bool:
            if name in excluded or name.split("/")[-1] in excluded:
                return False
            return conf.split == "all" or split_of(name, conf.val_percent) == conf.split

        self.procedural = conf.meshes == "procedural"
        self.entries = []  # (obj_id, name, MeshEntry | k)
        if self.procedural:
            want = max(math.ceil(conf.num_images / conf.views_per_object), conf.min_pool)
            k = 0
            while len(self.entries) < want and k < want * 1000 + 1000:
                name = procedural_name(k)
                if keep(name):
                    self.entries.append((k + 1, name, k))
                k += 1
        else:
            found = discover_meshes(conf.meshes)
            for i, e in enumerate(found):
                if keep(e.name):
                    self.entries.append((i + 1, e.name, e))
        if not self.entries:
            raise InputError(
                f"--meshes: no objects left for split {conf.split!r} after exclusions "
                f"({conf.meshes}; val_percent={conf.val_percent})"
            )
        self._cache: dict[int, object] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, i: int):
        """The :class:`~cogpose.synth.objects.SynthObject` at pool position ``i`` (cached, at most 128)."""
        from cogpose.synth.objects import load_mesh_entry
        from cogpose.synth.procedural import procedural_object

        if i not in self._cache:
            if len(self._cache) >= 128:
                self._cache.pop(next(iter(self._cache)))
            obj_id, name, src = self.entries[i]
            if self.procedural:
                self._cache[i] = procedural_object(src, obj_id=obj_id)
            else:
                self._cache[i] = load_mesh_entry(src, obj_id, self.conf.mesh_units, self.conf.mesh_scale)
        return self._cache[i]

    def target_index(self, image: int) -> int:
        perm = np.random.default_rng([self.conf.seed, 1]).permutation(len(self.entries))
        return int(perm[(image // self.conf.views_per_object) % len(self.entries)])


# ------------------------------------------------------------------------------------------------ one image
def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def render_image(lib: ObjectLibrary, image: int) -> dict:
    """Render image ``image`` of the generation: returns rgb ``[H, W, 3]`` uint8, depth ``[H, W]`` float32 mm,
    K, T_cam_world and the per-instance annotations (``gt``, ``gt_info``, ``mask``, ``mask_visib``)."""
    from cogpose.synth.renderer import render_scene, render_silhouette
    from cogpose.synth.scene import SceneConfig, apply_depth_noise, colour_jitter, perturb_mask, sample_scene

    conf = lib.conf
    rng = np.random.default_rng([conf.seed, 2, int(image)])
    tgt = lib.target_index(image)
    used = {tgt}

    def pick_other(r: np.random.Generator):
        free = [j for j in range(len(lib)) if j not in used]
        if not free:
            return None
        j = free[int(r.integers(len(free)))]
        used.add(j)
        return lib.get(j)

    sc = SceneConfig(
        width=conf.width, height=conf.height, max_distractors=conf.max_distractors,
        occluder_prob=conf.occluder_prob, depth_noise=conf.depth_noise, mask_noise=conf.mask_noise,
        colour_jitter=conf.colour_jitter, camera_step_deg=conf.camera_step_deg,
        elevation_deg=tuple(float(x) for x in conf.elevation_deg),
    )
    vps = int(conf.views_per_scene)
    layout = np.random.default_rng([conf.seed, 3, int(image) // vps]) if vps > 1 else None
    scene = sample_scene(rng, lib.get(tgt), pick_other, sc, layout_rng=layout, view_index=int(image) % vps)
    out = render_scene(scene.objects, scene.K, scene.width, scene.height, scene.light, scene.plane, scene.background)
    depth = apply_depth_noise(out.depth, out.normals, scene.K, rng, conf.depth_noise)
    rgb = colour_jitter(out.rgb, rng, conf.colour_jitter)
    gt, gt_info, masks, masks_visib = [], [], [], []
    for j, (obj, T) in enumerate(scene.objects):
        full = render_silhouette(obj, T, scene.K, scene.width, scene.height)
        vis = (out.inst == j) & full
        n_all = int(full.sum())
        if n_all == 0:
            continue
        written = perturb_mask(vis, rng) if (vis.any() and rng.random() < conf.mask_noise) else vis
        gt.append({
            "obj_id": int(obj.obj_id),
            "cam_R_m2c": [float(x) for x in T[:3, :3].reshape(-1)],
            "cam_t_m2c": [float(x) for x in T[:3, 3]],
        })
        gt_info.append({
            "bbox_obj": _bbox(full),
            "bbox_visib": _bbox(vis),
            "px_count_all": n_all,
            "px_count_valid": int((full & (depth > 0)).sum()),
            "px_count_visib": int(vis.sum()),
            "visib_fract": float(vis.sum() / n_all),
        })
        masks.append(full)
        masks_visib.append(written)
    return {
        "rgb": rgb, "depth": depth, "K": scene.K, "T_cam_world": scene.T_cam_world,
        "gt": gt, "gt_info": gt_info, "mask": masks, "mask_visib": masks_visib,
    }


def _json(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode("utf-8")


def encode_sample(key: str, img: dict, conf: SynthConfig) -> list[tuple[str, bytes]]:
    """Tar members ``[(name, bytes)]`` of one rendered image in BOP-webdataset layout."""
    import cv2

    from cogpose.data.shards import mask_to_rle

    bgr = np.ascontiguousarray(img["rgb"][:, :, ::-1])
    if conf.image_format == "jpg":
        ok, rgb_bytes = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(conf.jpeg_quality)])
    else:
        ok, rgb_bytes = cv2.imencode(".png", bgr)
    if not ok:  # pragma: no cover
        raise RuntimeError("cv2.imencode failed for the colour image")
    raw = np.clip(np.round(img["depth"] / conf.depth_scale), 0, 65535).astype(np.uint16)
    ok, depth_bytes = cv2.imencode(".png", raw)
    if not ok:  # pragma: no cover
        raise RuntimeError("cv2.imencode failed for the depth image")
    T_cw = img["T_cam_world"]
    camera = {
        "cam_K": [float(x) for x in np.asarray(img["K"]).reshape(-1)],
        "depth_scale": float(conf.depth_scale),
        "cam_R_w2c": [float(x) for x in T_cw[:3, :3].reshape(-1)],
        "cam_t_w2c": [float(x) for x in T_cw[:3, 3]],
        "im_size": [int(img["rgb"].shape[1]), int(img["rgb"].shape[0])],
    }
    return [
        (f"{key}.rgb.{conf.image_format}", rgb_bytes.tobytes()),
        (f"{key}.depth.png", depth_bytes.tobytes()),
        (f"{key}.camera.json", _json(camera)),
        (f"{key}.gt.json", _json(img["gt"])),
        (f"{key}.gt_info.json", _json(img["gt_info"])),
        (f"{key}.mask.json", _json({str(i): mask_to_rle(m) for i, m in enumerate(img["mask"])})),
        (f"{key}.mask_visib.json", _json({str(i): mask_to_rle(m) for i, m in enumerate(img["mask_visib"])})),
    ]


def write_tar(path: Path | BinaryIO, members: Iterable[tuple[str, bytes]]) -> None:
    """Write a tar (to a file or a binary stream) with fixed metadata (mtime 0, uid/gid 0, mode 644) so equal
    content gives equal bytes."""
    opened = tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) if isinstance(path, (str, Path)) else \
        tarfile.open(fileobj=path, mode="w", format=tarfile.USTAR_FORMAT)
    with opened as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            ti.mtime = 0
            ti.mode = 0o644
            ti.uid = ti.gid = 0
            ti.uname = ti.gname = ""
            tf.addfile(ti, io.BytesIO(data))


def _write_objects(out: Path, lib: ObjectLibrary) -> None:
    """Write ``objects.json`` (every pool entry) and ``models_info.json`` (objects loaded so far, merged with
    the file's previous content, so mesh folders are never loaded just for bookkeeping); procedural objects
    are also exported as ``models/obj_XXXXXX.ply`` in mm."""
    import trimesh

    info_path = out / "models_info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    objects = {}
    for i, (obj_id, name, src) in enumerate(lib.entries):
        objects[str(obj_id)] = {
            "name": name, "source": f"procedural:{src}" if lib.procedural else str(src.path),
            "split": lib.conf.split,
        }
        if lib.procedural and i not in lib._cache:
            lib.get(i)
        obj = lib._cache.get(i)
        if obj is None:
            continue
        v = obj.vertices.astype(np.float64)
        lo, hi = v.min(0), v.max(0)
        objects[str(obj_id)].update({"scale_to_mm": obj.scale_to_mm, "diameter_mm": obj.diameter})
        info[str(obj_id)] = {
            "diameter": obj.diameter, "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2]),
        }
        if lib.procedural:
            (out / "models").mkdir(exist_ok=True)
            p = out / "models" / f"obj_{obj_id:06d}.ply"
            if not p.exists():
                trimesh.Trimesh(v, obj.faces, process=False).export(str(p))
    for k, o in objects.items():
        if "diameter_mm" not in o and k in info:
            o["diameter_mm"] = info[k]["diameter"]
    (out / "objects.json").write_text(json.dumps(objects, indent=1))
    info_path.write_text(json.dumps(dict(sorted(info.items(), key=lambda kv: int(kv[0]))), indent=1))


def _render_shard(lib: ObjectLibrary, out: Path, s: int, on_image=None) -> None:
    """Render shard ``s`` and write it to ``shard-s.tar`` atomically when complete."""
    conf = lib.conf
    K = conf.images_per_shard
    members = []
    for i in range(s * K, min((s + 1) * K, conf.num_images)):
        img = render_image(lib, i)
        members.extend(encode_sample(f"{s:06d}_{i:06d}", img, conf))
        if on_image is not None:
            on_image()
    buf = io.BytesIO()
    write_tar(buf, members)
    atomic_write_bytes(buf.getvalue(), out / shard_name(s))


def _shard_job(conf_dict: dict, out: str, s: int) -> None:  # process-pool entry point
    conf = SynthConfig(**conf_dict)
    _render_shard(ObjectLibrary(conf), Path(out), s)


def generate(conf: SynthConfig, progress: bool = True, workers: int = 1) -> dict:
    """Run (or resume) a generation with ``workers`` processes (one shard per task; the output does not
    depend on ``workers``). Returns ``{"shards", "written", "skipped", "images", "seconds"}``."""
    from tqdm import tqdm

    conf.validate()
    out = Path(conf.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "synth_config.json"
    params = conf.params()
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old != params:
            diff = sorted(k for k in set(old) | set(params) if old.get(k) != params.get(k))
            raise InputError(
                f"--out: {out} holds a generation with other parameters ({', '.join(diff)}); "
                "use the same parameters to resume or another --out"
            )
    else:
        cfg_path.write_text(json.dumps(params, indent=1, sort_keys=True))
    lib = ObjectLibrary(conf)
    _write_objects(out, lib)
    K = conf.images_per_shard
    n_shards = math.ceil(conf.num_images / K)
    key_to_shard = {}
    todo = []
    for s in range(n_shards):
        for i in range(s * K, min((s + 1) * K, conf.num_images)):
            key_to_shard[f"{s:06d}_{i:06d}"] = s
        if not (out / shard_name(s)).exists():
            todo.append(s)
    done_images = sum(min((s + 1) * K, conf.num_images) - s * K for s in range(n_shards) if s not in todo)
    t0 = time.time()
    bar = tqdm(total=conf.num_images, initial=done_images, desc="synth", unit="img", disable=not progress)
    if workers <= 1 or len(todo) <= 1:
        for s in todo:
            _render_shard(lib, out, s, on_image=lambda: bar.update(1))
            if not lib.procedural:
                _write_objects(out, lib)
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        # spawn: a clean interpreter per worker (no forked Open3D / BLAS thread state)
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(_shard_job, asdict(conf), str(out), s): s for s in todo}
            for fut in cf.as_completed(futs):
                s = futs[fut]
                fut.result()
                bar.update(min((s + 1) * K, conf.num_images) - s * K)
        if not lib.procedural:  # record the objects of the last shard (workers hold their own caches)
            for i in {lib.target_index(j) for j in range(conf.num_images)}:
                lib.get(i)
            _write_objects(out, lib)
    bar.close()
    (out / "key_to_shard.json").write_text(json.dumps(key_to_shard))
    return {
        "shards": n_shards, "written": len(todo), "skipped": n_shards - len(todo),
        "images": conf.num_images, "seconds": time.time() - t0,
    }
