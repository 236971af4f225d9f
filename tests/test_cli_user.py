"""User-facing commands (demo, estimate, info): every bad input gives one clear error line and exit code 2.

Views are small synthetic RGB-D folders (a textured sphere cap at 600 mm) written with RGBDView.to_folder and then
broken one way at a time. Tests that need a model build a tiny untrained checkpoint with
cogpose.estimator.save_checkpoint (they skip while the estimator is not available).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cogpose.cli import main
from cogpose.errors import DeviceError, InputError

H, W = 240, 320
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------- fixtures
def _sphere_depth(radius=50.0, centre_z=600.0, offset=(0.0, 0.0), k=K, shape=(H, W)):
    """Depth [H, W] (mm) of the camera-facing half of a sphere, 0 elsewhere."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    c = np.array([offset[0], offset[1], centre_z])
    b = (d @ c)
    a = (d * d).sum(-1)
    disc = b * b - a * (c @ c - radius**2)
    s = (b - np.sqrt(np.clip(disc, 0, None))) / a
    return np.where(disc > 0, s, 0.0).astype(np.float32)


def _view(depth=None, rgb_seed=0, **kw):
    from cogpose.data.views import RGBDView

    depth = _sphere_depth(**kw) if depth is None else depth
    rng = np.random.default_rng(rgb_seed)
    rgb = rng.integers(0, 255, (*depth.shape, 3), dtype=np.uint8)
    return RGBDView(rgb=rgb, depth=depth, K=K.copy(), mask=depth > 0, name="synthetic")


def _folder(root: Path, name: str, view=None) -> Path:
    view = _view() if view is None else view
    return view.to_folder(root / name)


@pytest.fixture()
def pair(tmp_path):
    q = _folder(tmp_path, "query", _view(offset=(10.0, 0.0)))
    r = _folder(tmp_path, "reference", _view(rgb_seed=1))
    return q, r


def _camera(folder: Path) -> dict:
    return json.loads((folder / "camera.json").read_text())


def _set_camera(folder: Path, **changes) -> None:
    cam = _camera(folder)
    for k, v in changes.items():
        if v is None:
            cam.pop(k, None)
        else:
            cam[k] = v
    (folder / "camera.json").write_text(json.dumps(cam))


def _save(arr, path, mode=None):
    from PIL import Image

    Image.fromarray(arr, mode=mode).save(path) if mode else Image.fromarray(arr).save(path)


def _err(capsys, argv, *needles):
    """Run the CLI; assert exit 2, ONE stderr line naming the problem, no traceback; return the line."""
    code = main(argv)
    cap = capsys.readouterr()
    lines = [l for l in cap.err.splitlines() if l.strip()]
    assert code == 2, (code, cap.err, cap.out)
    assert len(lines) == 1, cap.err
    assert "Traceback" not in cap.err
    line = lines[0]
    assert line.startswith(f"cogpose {argv[0]}: error: "), line
    for n in needles:
        assert n.lower() in line.lower(), (n, line)
    return line


def _est(q, r, *extra):
    return ["estimate", "--query", str(q), "--reference", str(r), "--device", "cpu", *extra]


# --------------------------------------------------------------------------------------------- bad inputs of the data layer
@pytest.mark.parametrize("missing", ["rgb.png", "depth.png", "mask.png", "camera.json"])
def test_missing_file(capsys, pair, missing):
    q, r = pair
    # a query without mask.png is searched for the object (cogpose.detect); the reference needs its mask
    ((r if missing == "mask.png" else q) / missing).unlink()
    _err(capsys, _est(q, r), missing, "not found")


def test_missing_folder(capsys, pair, tmp_path):
    _, r = pair
    _err(capsys, _est(tmp_path / "nope", r), "nope", "not found")


def test_rgb_and_depth_sizes_disagree(capsys, pair):
    q, r = pair
    _save(np.zeros((H // 2, W // 2, 3), np.uint8), q / "rgb.png")
    _err(capsys, _est(q, r), "rgb.png", "differs")


def test_mask_and_depth_sizes_disagree(capsys, pair):
    q, r = pair
    _save(np.full((H + 10, W, ), 255, np.uint8), r / "mask.png")
    _err(capsys, _est(q, r), "mask.png", "differs", f"{W}x{H}")


def test_empty_mask(capsys, pair):
    q, r = pair
    _save(np.zeros((H, W), np.uint8), q / "mask.png")
    _err(capsys, _est(q, r), "mask.png", "empty")


def test_too_few_valid_depth_points(capsys, pair):
    q, r = pair
    m = np.zeros((H, W), np.uint8)
    m[119:122, 158:161] = 255  # 9 pixels on the object: almost empty after masking
    _save(m, q / "mask.png")
    _err(capsys, _est(q, r), "only 9 valid depth points", "32")


def test_mask_on_missing_depth(capsys, pair):
    q, r = pair
    m = np.zeros((H, W), np.uint8)
    m[:20, :20] = 255  # background corner: no depth at all
    _save(m, r / "mask.png")
    _err(capsys, _est(q, r), "only 0 valid depth points")


@pytest.mark.parametrize(
    "K_bad, needle",
    [
        ([float("nan"), 0, 159.5, 0, 300, 119.5, 0, 0, 1], "nan"),
        ([float("inf"), 0, 159.5, 0, 300, 119.5, 0, 0, 1], "inf"),
        ([-300.0, 0, 159.5, 0, 300, 119.5, 0, 0, 1], "positive"),
        ([300.0, 0, 159.5, 0, 0.0, 119.5, 0, 0, 1], "positive"),
        ([300.0, 0, 159.5, 0, 300, 119.5], "9 numbers"),
    ],
)
def test_bad_intrinsics(capsys, pair, K_bad, needle):
    q, r = pair
    _set_camera(r, cam_K=K_bad)  # json.dumps writes NaN / Infinity, which json.load reads back
    _err(capsys, _est(q, r), "camera.json", needle)


def test_depth_scale_missing(capsys, pair):
    q, r = pair
    _set_camera(q, depth_scale=None)
    _err(capsys, _est(q, r), "camera.json", "depth_scale missing")


def test_8bit_depth(capsys, pair):
    q, r = pair
    _save(np.full((H, W), 100, np.uint8), q / "depth.png")
    _err(capsys, _est(q, r), "depth.png", "8-bit")


def test_float_depth(capsys, pair):
    q, r = pair
    # a float32 image (TIFF content under the expected name): not a 16-bit PNG
    _save(np.full((H, W), 600.0, np.float32), q / "depth.png.tif", mode="F")
    (q / "depth.png.tif").replace(q / "depth.png")
    _err(capsys, _est(q, r), "depth.png", "floating-point")


def test_corrupt_image(capsys, pair):
    q, r = pair
    (q / "rgb.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    _err(capsys, _est(q, r), "rgb.png", "cannot read")


# --------------------------------------------------------------------------------------------- pair-level checks
def test_object_too_far(capsys, pair):
    q, r = pair
    _set_camera(q, depth_scale=_camera(q)["depth_scale"] * 100)  # ~60 m: a depth_scale mistake
    _err(capsys, _est(q, r), "query view", "too far", "100..10000 mm")


def test_object_too_near(capsys, pair):
    q, r = pair
    _set_camera(r, depth_scale=_camera(r)["depth_scale"] / 10)  # ~60 mm
    _err(capsys, _est(q, r), "reference view", "too near")


def test_very_different_scales(capsys, tmp_path):
    q = _folder(tmp_path, "q", _view(radius=50.0, centre_z=600.0))
    r = _folder(tmp_path, "r", _view(radius=220.0, centre_z=1500.0))
    _err(capsys, _est(q, r), "differ in size", "--allow-scale-mismatch")


def test_planar_cloud(capsys, tmp_path):
    depth = np.zeros((H, W), np.float32)
    depth[60:180, 80:240] = 700.0
    q = _folder(tmp_path, "q", _view(depth=depth))
    r = _folder(tmp_path, "r")
    _err(capsys, _est(q, r), "query view", "planar")


def test_check_pair_nan_depth_in_memory():
    from cogpose.checks import check_pair

    bad = _view()
    bad.depth[100, 100] = np.nan
    with pytest.raises(InputError, match="NaN"):
        check_pair(bad, _view())
    bad = _view()
    bad.depth[100, 100] = np.inf
    with pytest.raises(InputError, match="NaN/inf"):
        check_pair(_view(), bad)
    bad = _view()
    bad.K = bad.K.copy()
    bad.K[0, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        check_pair(_view(), bad)


def test_check_pair_accepts_good_pair_and_reports():
    from cogpose.checks import check_pair

    rep = check_pair(_view(offset=(5.0, 0.0)), _view())
    assert rep.warnings == [] and 0.9 < rep.scale_ratio < 1.2
    assert 540 < rep.query.median_depth_mm < 600 and 60 < rep.query.size_mm < 110
    big = _view(radius=220.0, centre_z=1500.0)
    rep = check_pair(_view(), big, allow_scale_mismatch=True)
    assert rep.scale_ratio > 3 and len(rep.warnings) == 1


def test_cuda_requested_but_absent(capsys, pair):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    q, r = pair
    _err(capsys, _est(q, r)[:-2] + ["--device", "cuda"], "cuda is not available", "--device cpu")
    with pytest.raises(DeviceError):
        from cogpose.device import resolve_device

        resolve_device("cuda:0")


def test_unknown_device(capsys, pair):
    q, r = pair
    _err(capsys, _est(q, r)[:-2] + ["--device", "tpu"], "--device")


# --------------------------------------------------------------------------------------------- masks and poses
def test_rle_mask_file_roundtrip_and_errors(tmp_path):
    pytest.importorskip("pycocotools")
    from cogpose.commands.estimate import load_mask_file
    from cogpose.data.detections import encode_mask

    m = _sphere_depth() > 0
    rle = encode_mask(m)
    (tmp_path / "rle.json").write_text(json.dumps(rle))
    (tmp_path / "ann.json").write_text(json.dumps([{"segmentation": rle, "score": 0.9}]))
    assert np.array_equal(load_mask_file(tmp_path / "rle.json", (H, W)), m)
    assert np.array_equal(load_mask_file(tmp_path / "ann.json", (H, W)), m)
    with pytest.raises(InputError, match="differs"):
        load_mask_file(tmp_path / "rle.json", (H + 1, W))
    (tmp_path / "two.json").write_text(json.dumps([{"segmentation": rle}, {"segmentation": rle}]))
    with pytest.raises(InputError, match="exactly one"):
        load_mask_file(tmp_path / "two.json", (H, W))
    (tmp_path / "empty.json").write_text(json.dumps(encode_mask(np.zeros((H, W), bool))))
    with pytest.raises(InputError, match="empty"):
        load_mask_file(tmp_path / "empty.json", (H, W))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="invalid JSON"):
        load_mask_file(tmp_path / "bad.json", (H, W))


def test_rle_mask_of_wrong_size_on_cli(capsys, pair, tmp_path):
    pytest.importorskip("pycocotools")
    from cogpose.data.detections import encode_mask

    q, r = pair
    (tmp_path / "m.json").write_text(json.dumps(encode_mask(np.ones((100, 100), bool))))
    _err(capsys, _est(q, r, "--mask", str(tmp_path / "m.json")), "m.json", "differs", f"{W}x{H}")


def test_pose_file_forms_and_errors(tmp_path):
    from cogpose.checks import load_pose_file

    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    forms = {
        "a.json": {"T_cam_model": T.tolist()},
        "b.json": T.tolist(),
        "c.json": {"R": np.eye(3).ravel().tolist(), "t": [1, 2, 3]},
        "d.json": {"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [1, 2, 3]},
        "e.json": T.ravel().tolist(),
    }
    for name, obj in forms.items():
        (tmp_path / name).write_text(json.dumps(obj))
        np.testing.assert_allclose(load_pose_file(tmp_path / name), T)
    bad = T.copy()
    bad[:3, :3] *= 2
    (tmp_path / "bad.json").write_text(json.dumps(bad.tolist()))
    with pytest.raises(InputError, match="not a rotation"):
        load_pose_file(tmp_path / "bad.json")
    (tmp_path / "keys.json").write_text(json.dumps({"pose": 1}))
    with pytest.raises(InputError, match="expected"):
        load_pose_file(tmp_path / "keys.json")
    with pytest.raises(InputError, match="not found"):
        load_pose_file(tmp_path / "none.json")


def test_bad_reference_pose_on_cli(capsys, pair, tmp_path):
    q, r = pair
    (tmp_path / "p.json").write_text(json.dumps([[1, 0, 0], [0, 1, 0]]))
    _err(capsys, _est(q, r, "--reference-pose", str(tmp_path / "p.json")), "p.json", "4x4")


def test_failed_estimate_writes_nothing(capsys, pair, tmp_path):
    q, r = pair
    (q / "depth.png").unlink()
    out, vis, vdir = tmp_path / "pose.json", tmp_path / "pose.png", tmp_path / "pics"
    _err(capsys, _est(q, r, "--out", str(out), "--vis", str(vis), "--vis-dir", str(vdir)), "depth.png")
    assert not out.exists() and not vis.exists() and not vdir.exists()
    out.write_text("previous")
    _err(capsys, _est(q, r, "--out", str(out)), "depth.png")
    assert out.read_text() == "previous"


def test_out_is_a_folder(capsys, pair, tmp_path):
    q, r = pair
    _err(capsys, _est(q, r, "--out", str(tmp_path)), "--out", "folder")


# --------------------------------------------------------------------------------------------- process level
def test_subprocess_one_line_and_debug_traceback(pair):
    q, r = pair
    (r / "mask.png").unlink()
    cmd = [sys.executable, "-m", "cogpose", "estimate", "--query", str(q), "--reference", str(r)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "mask.png: file not found" in p.stderr
    assert "Traceback" not in p.stderr and p.stdout == ""
    p = subprocess.run([sys.executable, "-m", "cogpose", "--debug", *cmd[3:]], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "Traceback" in p.stderr and "InputError" in p.stderr


def test_info_runs(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    for name in ("cogpose", "torch", "numpy", "open3d", "cv2", "transformers", "device:", "backbone:", "checkpoint:"):
        assert name in out
    assert main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["packages"]["numpy"] == np.__version__
    assert set(info["device"]) >= {"cuda_available", "default_device"}
    assert "found" in info["checkpoint"] and info["backbone"]["default"]


# --------------------------------------------------------------------------------------------- real data
@pytest.mark.data
def test_check_pair_accepts_real_ycbv_pairs(ycbv_root):
    """Masks of real frames bleed onto background / occluders: the checks must not reject same-object pairs."""
    from cogpose.checks import check_pair
    from cogpose.data.bop import BopDataset

    ds = BopDataset(ycbv_root)
    # obj 5 (mustard bottle) in scenes 1 and 2: partly occluded in scene 1, its mask_visib in image 20 holds
    # ~3 % background pixels 30 cm behind the object (this broke a naive percentile extent)
    views = [ds.view(1, 20, 3), ds.view(1, 7, 3), ds.view(2, 1, 0)]
    for a in views:
        for b in views:
            rep = check_pair(a, b)
            assert rep.scale_ratio < 2.0 and not rep.warnings
    assert all(900 < check_pair(v, v).query.median_depth_mm < 1200 for v in views)


# --------------------------------------------------------------------------------------------- with a (tiny, untrained) model
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """An untrained geometry-only COG (small conf) saved with the estimator's checkpoint writer."""
    estimator = pytest.importorskip("cogpose.estimator")
    from cogpose.model import COG, make_conf, small_conf

    model = COG(make_conf({"feat_dim": 0}, small_conf))
    return estimator.save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", model, backbone="none",
                                     meta={"note": "untrained test model"})


def test_estimate_writes_pose_json_and_pictures(capsys, pair, tmp_path, tiny_checkpoint):
    pytest.importorskip("matplotlib")
    pytest.importorskip("pycocotools")
    from PIL import Image

    from cogpose.data.detections import encode_mask

    q, r = pair
    T_r_model = np.eye(4)
    T_r_model[:3, 3] = [0.0, 0.0, 600.0]
    (tmp_path / "ref_pose.json").write_text(json.dumps({"T_cam_model": T_r_model.tolist()}))
    qmask = _sphere_depth(offset=(10.0, 0.0)) > 0
    (tmp_path / "qmask.json").write_text(json.dumps(encode_mask(qmask)))
    out, vis, vdir = tmp_path / "o" / "pose.json", tmp_path / "o" / "pose.png", tmp_path / "pics"
    code = main(_est(q, r, "--checkpoint", str(tiny_checkpoint), "--out", str(out), "--vis", str(vis),
                     "--vis-dir", str(vdir), "--reference-pose", str(tmp_path / "ref_pose.json"),
                     "--mask", str(tmp_path / "qmask.json")))
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "score" in cap.out and str(out) in cap.out
    doc = json.loads(out.read_text())
    T = np.asarray(doc["T_query_reference"])
    assert T.shape == (4, 4) and np.allclose(T[:3, :3], doc["R"]) and np.allclose(T[:3, 3], doc["t"])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert 0.0 <= doc["score"] <= 1.0 and 0.0 <= doc["overlap"] <= 1.0
    assert doc["backbone"] == "none" and doc["checkpoint"]["path"] == str(tiny_checkpoint)
    assert doc["checkpoint"]["cogpose_version"]
    assert {"features", "coarse", "fine", "total"} <= set(doc["timings"])
    assert doc["query_mask"].endswith("qmask.json") and doc["device"] == "cpu"
    # object pose in the query camera = T_q_r @ T_r_model
    np.testing.assert_allclose(np.asarray(doc["object_pose"]["T_cam_model"]), T @ T_r_model, atol=1e-6)
    assert "ground_truth" not in doc  # the query folder has no GT pose
    with Image.open(vis) as im:
        assert im.size == (W, H)
    for name, size in (("overlay", (W, H)), ("heatmap", (2 * W + 8, H + 22)), ("matches", (2 * W + 8, H)), ("clouds", None)):
        with Image.open(vdir / f"{name}.png") as im:
            assert im.format == "PNG" and (size is None or im.size == size)
    assert not [p for p in (tmp_path / "o").iterdir() if p.name.endswith(".tmp")]


def test_estimate_prints_json_without_out_and_reports_gt(capsys, tmp_path, tiny_checkpoint):
    # views exported with their GT poses (as `cogpose export-view` does): the error against the truth is reported
    qv, rv = _view(offset=(10.0, 0.0)), _view(rgb_seed=1)
    qv.pose = np.eye(4)
    qv.pose[:3, 3] = [10.0, 0.0, 600.0]
    rv.pose = np.eye(4)
    rv.pose[:3, 3] = [0.0, 0.0, 600.0]
    q, r = _folder(tmp_path, "q", qv), _folder(tmp_path, "r", rv)
    assert main(_est(q, r, "--checkpoint", str(tiny_checkpoint))) == 0
    doc = json.loads(capsys.readouterr().out)
    gt = doc["ground_truth"]
    np.testing.assert_allclose(np.asarray(gt["T_query_reference"])[:3, 3], [10.0, 0.0, 0.0], atol=1e-6)
    assert gt["rotation_error_deg"] >= 0 and gt["translation_error_mm"] >= 0


def test_estimate_points_option_sets_the_sampling(capsys, pair, tiny_checkpoint):
    q, r = pair
    assert main(_est(q, r, "--checkpoint", str(tiny_checkpoint), "--points", "64,16")) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["sampling"] == {"n_fine": 64, "n_coarse": 16}
    assert 0 < doc["num_points"]["query"] <= 64 and 0 < doc["num_points"]["reference"] <= 64
    _err(capsys, _est(q, r, "--checkpoint", str(tiny_checkpoint), "--points", "64"), "--points", "N_FINE,N_COARSE")
    _err(capsys, _est(q, r, "--checkpoint", str(tiny_checkpoint), "--points", "16,64"), "--points", "N_COARSE <= N_FINE")


def test_truncated_checkpoint(capsys, pair, tmp_path, tiny_checkpoint):
    q, r = pair
    bad = tmp_path / "trunc.pt"
    data = Path(tiny_checkpoint).read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    out = tmp_path / "pose.json"
    _err(capsys, _est(q, r, "--checkpoint", str(bad), "--out", str(out)), "trunc.pt", "truncated")
    assert not out.exists()
    (tmp_path / "garbage.pt").write_text("not a checkpoint")
    _err(capsys, _est(q, r, "--checkpoint", str(tmp_path / "garbage.pt")), "garbage.pt")
    _err(capsys, _est(q, r, "--checkpoint", str(tmp_path / "absent.pt")), "absent.pt", "not found")


def test_checkpoint_from_another_version(capsys, pair, tmp_path, tiny_checkpoint):
    import torch

    import cogpose

    q, r = pair
    obj = torch.load(tiny_checkpoint, map_location="cpu", weights_only=False)
    obj["cogpose_version"] = "9.7.0"
    torch.save(obj, tmp_path / "old.pt")
    line = _err(capsys, _est(q, r, "--checkpoint", str(tmp_path / "old.pt")), "old.pt", "9.7.0", cogpose.__version__)
    assert "incompatible" in line


def test_demo_with_checkpoint(capsys, tmp_path, tiny_checkpoint):
    """The demo end to end on the rendered pair (untrained model: only the plumbing is checked)."""
    pytest.importorskip("open3d")
    pytest.importorskip("trimesh")
    from PIL import Image

    out = tmp_path / "demo"
    assert main(["demo", "--checkpoint", str(tiny_checkpoint), "--out", str(out), "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "rotation" in text and "score" in text and "ycb_a_toy_airplane (CC-BY-4.0)" in text
    doc = json.loads((out / "result.json").read_text())
    for key in ("T_query_reference_estimated", "T_query_reference_true", "score", "rotation_error_deg",
                "translation_error_mm", "timings"):
        assert key in doc
    assert doc["object"] == "ycb_a_toy_airplane" and doc["object_licence"] == "CC-BY-4.0"
    assert "Calli" in doc["object_attribution"] and doc["object_held_out"]
    T_true = np.asarray(doc["T_query_reference_true"])
    angle = np.degrees(np.arccos(np.clip((np.trace(T_true[:3, :3]) - 1) / 2, -1, 1)))
    assert 60.0 <= doc["true_rotation_deg"] <= 75.0 and abs(angle - doc["true_rotation_deg"]) < 1e-6
    assert doc["rotation_error_deg"] >= 0 and doc["translation_error_mm"] >= 0
    with Image.open(out / "overlay.png") as im:
        assert im.size == (640, 480)
    with Image.open(out / "panel.png") as im:  # overlay, confidence maps and matches in one picture
        assert im.width > 600 and im.height > 3 * 240
    assert not (out / "heatmap.png").exists()  # the separate pictures only with --all-pictures


def test_demo_procedural_object_writes_the_picture_in_the_working_folder(capsys, monkeypatch, tmp_path,
                                                                         tiny_checkpoint):
    pytest.importorskip("open3d")
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--checkpoint", str(tiny_checkpoint), "--object", "procedural", "--seed", "3",
                 "--device", "cpu"]) == 0
    assert "proc_000002" in capsys.readouterr().out
    assert (tmp_path / "cogpose_demo.png").stat().st_size > 10_000 and not (tmp_path / "result.json").exists()


def test_demo_without_shipped_checkpoint_fails_clearly(capsys, monkeypatch, tmp_path):
    checkpoint_module = pytest.importorskip("cogpose.inference.checkpoint")
    pytest.importorskip("open3d")
    monkeypatch.setattr(checkpoint_module, "DEFAULT_CHECKPOINT", tmp_path / "cog_default.pt")
    monkeypatch.chdir(tmp_path)
    _err(capsys, ["demo", "--device", "cpu"], "checkpoint", "--checkpoint")
    assert not (tmp_path / "cogpose_demo.png").exists()


def test_info_reports_checkpoint(capsys, monkeypatch, tmp_path, tiny_checkpoint):
    checkpoint_module = pytest.importorskip("cogpose.inference.checkpoint")
    import cogpose

    monkeypatch.setattr(checkpoint_module, "DEFAULT_CHECKPOINT", Path(tiny_checkpoint))
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    line = next(l for l in out.splitlines() if l.startswith("checkpoint:"))
    assert str(tiny_checkpoint) in line and "MB" in line and cogpose.__version__ in line
    # the points per view it samples: its training sampling, or the inference sampling it names
    import torch

    meta = torch.load(tiny_checkpoint, weights_only=False)["meta"]
    if isinstance(meta.get("n_fine"), int):
        assert f"points {meta['n_fine']} / {meta['n_coarse']}" in line
    from cogpose.commands.info import _sampling_text

    assert _sampling_text({"n_fine": 512, "n_coarse": 128, "inference": {"n_fine": 1024, "n_coarse": 256}}) == (
        "1024 / 256 (trained on 512 / 128)")
    assert _sampling_text({"n_fine": 512, "n_coarse": 128}) == "512 / 128" and _sampling_text({}) is None
    bad = tmp_path / "cog_default.pt"
    bad.write_bytes(Path(tiny_checkpoint).read_bytes()[:1000])
    monkeypatch.setattr(checkpoint_module, "DEFAULT_CHECKPOINT", bad)
    assert main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["checkpoint"]["found"] and "truncated" in info["checkpoint"]["error"]


def test_demo_pair_truth_and_determinism():
    """The demo pair's known T_q_r maps the reference surface onto the query surface; same seed, same pair."""
    pytest.importorskip("open3d")
    pytest.importorskip("trimesh")
    import torch

    from cogpose.checks import check_pair
    from cogpose.demo_scene import DEMO_K, ROTATION_RANGE_DEG, make_demo_pair

    assert ROTATION_RANGE_DEG[0] >= 60.0
    a = make_demo_pair(1)
    assert ROTATION_RANGE_DEG[0] <= a.rotation_deg <= ROTATION_RANGE_DEG[1]
    assert a.object_name == "ycb_a_toy_airplane" and a.licence == "CC-BY-4.0"
    assert a.query.rgb.shape == (480, 640, 3) and np.array_equal(a.query.K, DEMO_K)
    check_pair(a.query, a.reference)
    qp, _ = a.query.points()
    rp, _ = a.reference.points()
    moved = rp @ a.T_q_r[:3, :3].T + a.T_q_r[:3, 3]
    d = torch.cdist(torch.from_numpy(moved[::7]).double(), torch.from_numpy(qp).double()).min(1).values.numpy()
    assert np.median(d) < 2.0  # mm: the overlap region coincides (sensor noise only)
    wrong = moved + np.array([0.0, 0.0, 20.0])  # the truth shifted by 20 mm along the viewing direction
    d_wrong = torch.cdist(torch.from_numpy(wrong[::7]).double(), torch.from_numpy(qp).double()).min(1).values.numpy()
    assert np.median(d_wrong) > 5 * np.median(d)
    b = make_demo_pair(1)
    assert np.array_equal(a.query.depth, b.query.depth) and np.array_equal(a.T_q_r, b.T_q_r)
    c = make_demo_pair(2)
    assert not np.allclose(a.T_q_r, c.T_q_r)


def test_demo_object_is_shipped_complete_small_and_held_out():
    """The demo scan: textured, licensed with attribution, small, not a training mesh of the shipped checkpoint."""
    pytest.importorskip("trimesh")
    from PIL import Image

    from cogpose.demo_scene import DEMO_MESH_DIR, load_demo_object
    from cogpose.synth.objects import split_of

    names = {p.name for p in DEMO_MESH_DIR.iterdir()}
    assert {"model.obj", "model.mtl", "texture.png", "object.json", "ATTRIBUTION.md"} <= names
    assert sum(p.stat().st_size for p in DEMO_MESH_DIR.iterdir()) < 1_000_000
    with Image.open(DEMO_MESH_DIR / "texture.png") as im:
        assert max(im.size) <= 256
    assert "CC-BY-4.0" in (DEMO_MESH_DIR / "ATTRIBUTION.md").read_text()
    obj, meta = load_demo_object()
    assert obj.colour_kind == "texture" and len(obj.faces) <= 8000
    assert 300.0 < obj.diameter < 500.0  # mm (bounding-box diagonal): metres were converted
    assert split_of(meta["name"]) == "val"  # held out by name hash from the training meshes


@pytest.mark.data
def test_documented_ycbv_example(capsys, ycbv_root, tmp_path, tiny_checkpoint):
    """docs/USAGE.md section 6: export two BOP instances with export-view, then estimate on them."""
    import cogpose.commands.export_view  # noqa: F401 - skip cleanly below if the data helper's command is absent

    ref, qry = tmp_path / "reference", tmp_path / "query"
    assert main(["export-view", "--dataset", str(ycbv_root), "--scene", "1", "--image", "1", "--gt", "3", "--out", str(ref)]) == 0
    assert main(["export-view", "--dataset", str(ycbv_root), "--scene", "2", "--image", "20", "--gt", "0", "--out", str(qry)]) == 0
    capsys.readouterr()
    out = tmp_path / "pose.json"
    assert main(_est(qry, ref, "--checkpoint", str(tiny_checkpoint), "--out", str(out), "--vis", str(tmp_path / "o.png"))) == 0
    doc = json.loads(out.read_text())
    from cogpose.data.bop import BopDataset

    ds = BopDataset(ycbv_root)
    T_true = ds.pose(2, 20, 0) @ np.linalg.inv(ds.pose(1, 1, 3))
    np.testing.assert_allclose(np.asarray(doc["ground_truth"]["T_query_reference"]), T_true, atol=1e-3)
    np.testing.assert_allclose(np.asarray(doc["object_pose"]["T_cam_model"]),
                               np.asarray(doc["T_query_reference"]) @ ds.pose(1, 1, 3), atol=1e-3)
    assert doc["checks"]["scale_ratio"] < 2.0 and (tmp_path / "o.png").stat().st_size > 1000


def test_estimate_novel_views_option_reports_the_rendering(capsys, pair, tiny_checkpoint):
    """``--novel-views on``: the JSON says which rendering of the reference the query was matched to; a model
    without image features refuses it in one line."""
    q, r = pair
    assert main(_est(q, r, "--novel-views", "on", "--points", "256,64")) == 0
    doc = json.loads(capsys.readouterr().out)
    nv = doc["novel_view"]
    assert set(nv) >= {"candidate", "support", "tilt_deg", "rotation", "refined", "cached"}
    assert nv["refined"] is False and np.asarray(nv["rotation"]).shape == (3, 3)
    _err(capsys, _est(q, r, "--checkpoint", str(tiny_checkpoint), "--novel-views", "on"), "--novel-views", "feat_dim")


def test_estimate_robust_solve_option(capsys, pair):
    """``--robust-solve 3``: the network's fine pose from its plan's hard matches, reweighted; the JSON says so; a
    negative count is refused in one line naming the option."""
    q, r = pair
    assert main(_est(q, r, "--pipeline", "paper", "--robust-solve", "3", "--points", "256,64")) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["robust_solve"] == 3 and np.isfinite(np.asarray(doc["T_query_reference"])).all()
    assert main(_est(q, r, "--pipeline", "paper", "--points", "256,64")) == 0
    assert json.loads(capsys.readouterr().out)["robust_solve"] == 0
    _err(capsys, _est(q, r, "--robust-solve", "-1"), "--robust-solve")
