"""Synthetic generator: procedural objects, ray-cast renderer, shard writer, resume/determinism, CLI."""

from __future__ import annotations

import hashlib
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

from cogpose.cli import main as cli_main
from cogpose.errors import InputError

pytest.importorskip("open3d")
pytest.importorskip("trimesh")
pytest.importorskip("pycocotools")

SMALL = ["--width", "160", "--height", "120", "--no-progress"]


def _synth(out: Path, *extra: str) -> int:
    return cli_main(["synth", "--out", str(out), *SMALL, *extra])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "tiny"
    args = ["--num-images", "10", "--views-per-object", "3", "--images-per-shard", "4", "--seed", "5"]
    assert _synth(out, *args) == 0
    return out


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mesh_distance(vertices: np.ndarray, faces: np.ndarray, T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    v = (vertices @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    sc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    return sc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


# ------------------------------------------------------------------------------------------ procedural
def test_procedural_objects_deterministic_and_varied():
    from cogpose.synth.procedural import procedural_object

    a, b = procedural_object(7), procedural_object(7)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    objs = [procedural_object(k) for k in range(24)]
    families = {o.source for o in objs}
    assert len(families) >= 4, families
    for o in objs:
        assert 45.0 <= o.diameter <= 330.0
        assert o.faces.max() < len(o.vertices)
        n = np.linalg.norm(o.vertex_normals, axis=1)
        assert np.allclose(n, 1.0, atol=1e-4)
        col = o.solid.evaluate(o.vertices[:200])
        assert col.shape == (min(200, len(o.vertices)), 3) and col.min() >= 0 and col.max() <= 1
    # surfaces are coloured, not all grey
    assert np.mean([o.solid.palette.std() > 0.02 for o in objs]) > 0.5


def test_split_is_a_stable_partition():
    from cogpose.synth.objects import split_of

    names = [f"proc_{k:06d}" for k in range(2000)]
    val = [n for n in names if split_of(n, 10.0) == "val"]
    assert 0.06 < len(val) / len(names) < 0.14
    assert all(split_of(n, 10.0) == "val" for n in val)  # deterministic
    assert all(split_of(n, 0.0) == "train" for n in names)


# ------------------------------------------------------------------------------------------ renderer
def test_renderer_pixel_convention_and_depth():
    """A sphere on the optical axis through pixel (cx, cy): depth is exact and centred on that integer pixel."""
    from cogpose.synth.objects import SynthObject, welded_vertex_normals
    from cogpose.synth.procedural import _sphere
    from cogpose.synth.renderer import Light, render_scene

    from cogpose.synth.scene import random_rotation_np

    v, f = _sphere(160, 81)
    v = v @ random_rotation_np(np.random.default_rng(1)).T * 40.0  # no vertex exactly on the optical axis
    obj = SynthObject("sphere", 1, v.astype(np.float32), f.astype(np.int32), welded_vertex_normals(v, f))
    K = np.array([[300.0, 0, 40.0], [0, 300.0, 30.0], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 500.0
    out = render_scene([(obj, T)], K, 81, 61, Light(np.array([0, 0, -1.0]), np.ones(3)))
    assert out.inst[30, 40] == 0 and out.inst[0, 0] == -1
    assert abs(out.depth[30, 40] - 460.0) < 0.05  # front pole at z = 500 - 40
    m = out.inst == 0
    # centred on the integer principal point (u = 40, v = 30); a half-pixel convention error would show
    ys, xs = np.nonzero(m)
    assert abs(xs.mean() - 40.0) < 0.05 and abs(ys.mean() - 30.0) < 0.05
    z = out.depth[ys, xs].astype(np.float64)
    p = np.stack([(xs - 40.0) * z / 300.0, (ys - 30.0) * z / 300.0, z], 1)
    r = np.linalg.norm(p - [0, 0, 500.0], axis=1)
    assert np.abs(r - 40.0).max() < 0.2  # tessellation error only
    # lit from the camera side: the centre is brighter than the rim
    assert out.rgb[30, 40].mean() > out.rgb[ys[0], xs[0]].mean()


def test_depth_noise_and_mask_noise_models():
    from cogpose.synth.scene import apply_depth_noise, perturb_mask

    rng = np.random.default_rng(0)
    depth = np.full((120, 160), 800.0, np.float32)
    depth[40:80, 60:100] = 600.0
    normals = np.zeros((120, 160, 3), np.float32)
    normals[..., 2] = -1.0
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    noisy = apply_depth_noise(depth, normals, K, rng, 1.0)
    valid = noisy > 0
    assert 0.8 < valid.mean() < 1.0  # some missing pixels, mostly valid
    err = (noisy - depth)[valid]
    assert 0.3 < err.std() < 5.0 and abs(np.median(err)) < 1.0
    # missing data concentrates on the depth edges
    edge = np.zeros_like(valid)
    edge[39:41, 60:100] = edge[79:81, 60:100] = True
    assert (~valid[edge]).mean() > (~valid[~edge]).mean()
    assert np.array_equal(apply_depth_noise(depth, normals, K, rng, 0.0), depth)
    mask = np.zeros((120, 160), bool)
    mask[30:90, 40:120] = True
    pm = perturb_mask(mask, rng)
    iou = (pm & mask).sum() / (pm | mask).sum()
    assert 0.7 < iou < 1.0


# ------------------------------------------------------------------------------------------ generation
def test_synth_writes_bop_webdataset_shards(tiny: Path):
    from cogpose.data.shards import decode_sample, expand_shards, iter_shard_samples, rle_to_mask

    shards = expand_shards(tiny)
    assert [Path(s).name for s in shards] == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    names = tarfile.open(shards[0]).getnames()
    key = "000000_000000"
    for suffix in ("rgb.jpg", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json", "mask_visib.json"):
        assert f"{key}.{suffix}" in names
    k2s = json.loads((tiny / "key_to_shard.json").read_text())
    assert len(k2s) == 10 and k2s["000002_000009"] == 2
    objects = json.loads((tiny / "objects.json").read_text())
    import trimesh

    n_inst = 0
    for sample in iter_shard_samples(shards):
        d = decode_sample(sample)
        assert d["rgb"].shape == (120, 160, 3) and d["depth"].shape == (120, 160)
        assert d["rgb"].std() > 5  # textured, shaded, not blank
        full = json.loads(sample["mask.json"])
        for i, g in enumerate(d["gt"]):
            info = d["gt_info"][i]
            assert str(g["obj_id"]) in objects
            assert 0 <= info["px_count_visib"] <= info["px_count_all"]
            assert info["px_count_all"] == int(rle_to_mask(full[str(i)]).sum())
            assert abs(info["visib_fract"] - info["px_count_visib"] / info["px_count_all"]) < 1e-6
            R = g["T"][:3, :3]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            # back-projected visible depth lies on the GT-posed model surface (mm)
            m = d["mask_visib"][i] & (d["depth"] > 0)
            if m.sum() < 30:
                continue
            ys, xs = np.nonzero(m)
            K = d["K"]
            z = d["depth"][ys, xs].astype(np.float64)
            pts = np.stack([(xs - K[0, 2]) * z / K[0, 0], (ys - K[1, 2]) * z / K[1, 1], z], 1)
            mesh = trimesh.load(tiny / "models" / f"obj_{g['obj_id']:06d}.ply", process=False)
            dist = _mesh_distance(np.asarray(mesh.vertices), mesh.faces, g["T"], pts)
            assert np.median(dist) < 5.0, (d["key"], i, np.median(dist))
            n_inst += 1
    assert n_inst >= 10


def test_resume_regenerates_identically(tiny: Path, tmp_path: Path):
    before = {p.name: _sha(p) for p in sorted(tiny.glob("shard-*.tar"))}
    last = tiny / "shard-000002.tar"
    last.unlink()
    (tiny / "shard-000001.tar.tmp").write_bytes(b"partial leftovers")
    args = ["--num-images", "10", "--views-per-object", "3", "--images-per-shard", "4", "--seed", "5"]
    assert _synth(tiny, *args) == 0
    after = {p.name: _sha(p) for p in sorted(tiny.glob("shard-*.tar"))}
    assert after == before
    # a different seed in the same folder is refused with a clear error
    assert _synth(tiny, "--num-images", "10", "--views-per-object", "3", "--images-per-shard", "4", "--seed", "6") == 2
    with pytest.raises(InputError, match="seed"):
        cli_main(["synth", "--debug", "--out", str(tiny), *SMALL, *args[:-1], "6"])
    # a fresh folder with the same seed, rendered by 2 processes, reproduces the first two shards
    fresh = tmp_path / "fresh"
    assert _synth(fresh, "--num-images", "8", "--views-per-object", "3", "--images-per-shard", "4", "--seed", "5",
                  "--workers", "2") == 0
    assert _sha(fresh / "shard-000000.tar") == before["shard-000000.tar"]
    assert _sha(fresh / "shard-000001.tar") == before["shard-000001.tar"]


def test_split_and_exclude_list(tmp_path: Path):
    from cogpose.synth.writer import ObjectLibrary, SynthConfig

    train = ObjectLibrary(SynthConfig(num_images=40, views_per_object=1, split="train"))
    val = ObjectLibrary(SynthConfig(num_images=40, views_per_object=1, split="val", val_percent=10.0))
    tn = {e[1] for e in train.entries}
    vn = {e[1] for e in val.entries}
    assert len(vn) == 40 and not (tn & vn)
    excl = tmp_path / "exclude.txt"
    first = sorted(tn)[0]
    excl.write_text(f"# eval objects\n{first}\n")
    lib = ObjectLibrary(SynthConfig(num_images=40, views_per_object=1, split="train", exclude_list=str(excl)))
    assert first not in {e[1] for e in lib.entries}
    with pytest.raises(InputError, match="exclude_list"):
        ObjectLibrary(SynthConfig(exclude_list=str(tmp_path / "missing.txt")))
    with pytest.raises(InputError, match="num-images"):
        SynthConfig(num_images=0).validate()


def test_mesh_folder_with_textures(train_meshes: Path, tmp_path: Path):
    """Real textured meshes (metres) are found, scaled to mm, rendered with their textures."""
    from cogpose.synth.objects import discover_meshes, load_mesh_entry

    manifest = {m["name"]: m for m in json.loads((train_meshes / "manifest.json").read_text())}
    names = sorted(manifest)[:3]
    folder = tmp_path / "meshes"
    folder.mkdir()
    for n in names:  # a small mesh folder without manifest: one sub-folder per object
        (folder / n).symlink_to(train_meshes / n, target_is_directory=True)
    entries = discover_meshes(folder)
    assert [e.name for e in entries] == names
    obj = load_mesh_entry(entries[0], 1)
    assert obj.colour_kind == "texture" and obj.texture is not None
    assert obj.scale_to_mm == 1000.0
    assert abs(obj.diameter - 1000 * np.linalg.norm(manifest[names[0]]["extent_m"])) < 2.0
    out = tmp_path / "out"
    assert _synth(out, "--meshes", str(folder), "--split", "all", "--num-images", "3", "--views-per-object", "3",
                  "--images-per-shard", "3") == 0
    from cogpose.data.shards import decode_sample, expand_shards, iter_shard_samples

    samples = [decode_sample(s) for s in iter_shard_samples(expand_shards(out))]
    assert len(samples) == 3
    assert all(any(g["obj_id"] in (1, 2, 3) for g in s["gt"]) for s in samples)


def _target_poses(out: Path) -> tuple[list, list, list, list]:
    """Per image of a generation: camera ``T_cam_world``, the target's ``T_world_model`` and ``T_cam_model``, its
    obj_id."""
    from cogpose.data.shards import decode_sample, expand_shards, iter_shard_samples

    cams, T_world_model, T_cam_model, ids = [], [], [], []
    for sample in iter_shard_samples(expand_shards(out)):
        d = decode_sample(sample)
        cam = json.loads(sample["camera.json"])
        T_cw = np.eye(4)
        T_cw[:3, :3] = np.asarray(cam["cam_R_w2c"]).reshape(3, 3)
        T_cw[:3, 3] = cam["cam_t_w2c"]
        cams.append(T_cw)
        T_cam_model.append(d["gt"][0]["T"])
        T_world_model.append(np.linalg.inv(T_cw) @ d["gt"][0]["T"])
        ids.append(d["gt"][0]["obj_id"])
    return cams, T_world_model, T_cam_model, ids


def test_views_per_scene_share_one_layout(tmp_path: Path):
    """--views-per-scene: consecutive images show one static layout (same target pose in the world, same
    distractors) from different cameras; an image of the layout is a pure function of (seed, image)."""

    out = tmp_path / "vps"
    args = ["--num-images", "6", "--views-per-object", "6", "--views-per-scene", "3", "--images-per-shard", "6",
            "--seed", "4", "--occluder-prob", "0"]
    assert _synth(out, *args) == 0
    cams, T_world_model, _, ids = _target_poses(out)
    assert len(T_world_model) == 6
    for a, b in ((0, 1), (0, 2), (3, 4), (3, 5)):  # same layout: same target pose in the world, other camera
        assert np.allclose(T_world_model[a], T_world_model[b], atol=1e-3), (a, b)
        assert not np.allclose(cams[a], cams[b], atol=1e-3)
    assert not np.allclose(T_world_model[0][:3, :3], T_world_model[3][:3, :3], atol=1e-2)  # a new layout
    assert len(set(ids)) == 1  # one target object for the 6 views (views-per-object 6)
    with pytest.raises(InputError, match="views-per-scene"):
        cli_main(["synth", "--debug", "--out", str(tmp_path / "bad"), *SMALL, "--views-per-object", "4",
                  "--views-per-scene", "3"])


def test_camera_step_films_one_layout_along_a_path(tmp_path: Path):
    """--camera-step: the views of a layout are frames of one camera path: consecutive frames a few degrees apart
    (the azimuth step plus a little drift and jitter), the rotation growing along the path; the layout itself
    (the target's pose in the world) is shared as with independent cameras."""

    out = tmp_path / "path"
    assert _synth(out, "--num-images", "8", "--views-per-object", "8", "--views-per-scene", "8", "--camera-step",
                  "6", "--images-per-shard", "8", "--seed", "2", "--occluder-prob", "0") == 0
    _, T_world_model, T_cam_model, _ = _target_poses(out)
    R = [T[:3, :3] for T in T_cam_model]

    from cogpose.geometry.transforms import rotation_error_deg

    assert len(R) == 8
    steps = [float(rotation_error_deg(R[k], R[k + 1])) for k in range(7)]
    assert max(steps) < 12.0 and min(steps) > 0.5, steps
    assert rotation_error_deg(R[0], R[7]) > 25.0  # 7 steps of 6 deg of azimuth
    assert all(np.allclose(T_world_model[0], T, atol=1e-3) for T in T_world_model[1:])
    with pytest.raises(InputError, match="camera-step"):
        cli_main(["synth", "--debug", "--out", str(tmp_path / "bad"), *SMALL, "--camera-step", "5"])
