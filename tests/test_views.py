"""RGBDView: folder layout round trip and one clear error per bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cogpose.data.views import RGBDView, read_depth
from cogpose.errors import InputError

H, W = 48, 64
K = np.array([[80.0, 0.0, 31.5], [0.0, 82.0, 23.5], [0.0, 0.0, 1.0]])


def _synthetic_view(seed: int = 0) -> RGBDView:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth = (600.0 + rng.integers(0, 4000, size=(H, W)) * 0.1).astype(np.float32)  # multiples of 0.1 mm
    depth[rng.random((H, W)) < 0.1] = 0.0
    mask = np.zeros((H, W), dtype=bool)
    mask[10:30, 20:50] = True
    pose = np.eye(4)
    pose[:3, 3] = [10.0, -5.0, 700.0]
    return RGBDView(rgb=rgb, depth=depth, K=K, mask=mask, pose=pose, obj_id=3, scene_id=1, im_id=7, gt_id=0, name="syn")


@pytest.fixture()
def view_dir(tmp_path: Path) -> Path:
    return _synthetic_view().to_folder(tmp_path / "view")


def test_round_trip(view_dir: Path) -> None:
    v0 = _synthetic_view()
    cam = json.loads((view_dir / "camera.json").read_text())
    assert cam["depth_scale"] == pytest.approx(0.1)
    assert np.asarray(Image.open(view_dir / "depth.png")).dtype == np.uint16
    v = RGBDView.from_folder(view_dir)
    np.testing.assert_array_equal(v.rgb, v0.rgb)
    np.testing.assert_allclose(v.depth, v0.depth, atol=1e-3)
    np.testing.assert_array_equal(v.mask, v0.mask)
    np.testing.assert_allclose(v.K, K)
    np.testing.assert_allclose(v.pose, v0.pose)
    assert (v.obj_id, v.scene_id, v.im_id, v.gt_id, v.name) == (3, 1, 7, 0, "syn")
    assert v.depth.dtype == np.float32 and v.mask.dtype == np.bool_ and v.K.dtype == np.float64


def test_points_backprojection(view_dir: Path) -> None:
    v = RGBDView.from_folder(view_dir)
    pts, uv = v.points()
    assert pts.shape[0] == uv.shape[0] == v.num_valid_points()
    assert pts.dtype == np.float32 and uv.dtype == np.int64
    u, r = uv[:, 0], uv[:, 1]
    assert v.mask[r, u].all()
    z = v.depth[r, u]
    np.testing.assert_allclose(pts[:, 2], z, rtol=1e-6)
    np.testing.assert_allclose(pts[:, 0], (u - K[0, 2]) * z / K[0, 0], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(pts[:, 1], (r - K[1, 2]) * z / K[1, 1], rtol=1e-5, atol=1e-3)


def test_large_depth_uses_coarser_scale(tmp_path: Path) -> None:
    v = _synthetic_view()
    v.depth[v.depth > 0] = 9000.0  # does not fit 16 bits at 0.1 mm
    RGBDView.to_folder(v, tmp_path / "far")
    assert json.loads((tmp_path / "far" / "camera.json").read_text())["depth_scale"] == 1.0
    np.testing.assert_allclose(RGBDView.from_folder(tmp_path / "far").depth, v.depth)


def test_mask_override(view_dir: Path) -> None:
    m = np.zeros((H, W), dtype=bool)
    m[0:10, 0:10] = True
    (view_dir / "mask.png").unlink()  # not needed when a mask is given
    v = RGBDView.from_folder(view_dir, mask=m)
    np.testing.assert_array_equal(v.mask, m)


# ---------------------------------------------------------------------------------------------- bad inputs
def _expect(view_dir: Path, *fragments: str, **kw) -> None:
    with pytest.raises(InputError) as info:
        RGBDView.from_folder(view_dir, **kw)
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, msg


@pytest.mark.parametrize("name", ["rgb.png", "depth.png", "mask.png", "camera.json"])
def test_missing_file(view_dir: Path, name: str) -> None:
    (view_dir / name).unlink()
    _expect(view_dir, name, "not found")


def test_missing_folder(tmp_path: Path) -> None:
    _expect(tmp_path / "nope", "nope", "not found")


def test_rgb_size_disagrees(view_dir: Path) -> None:
    Image.fromarray(np.zeros((H + 2, W, 3), np.uint8)).save(view_dir / "rgb.png")
    _expect(view_dir, "depth.png", "rgb.png", "differs")


def test_mask_depth_size_mismatch(view_dir: Path) -> None:
    Image.fromarray(np.full((H, W - 4), 255, np.uint8)).save(view_dir / "mask.png")
    _expect(view_dir, "mask.png", "depth.png", "differs")


def test_empty_mask(view_dir: Path) -> None:
    Image.fromarray(np.zeros((H, W), np.uint8)).save(view_dir / "mask.png")
    _expect(view_dir, "mask.png", "empty")


def test_too_few_depth_points(view_dir: Path) -> None:
    m = np.zeros((H, W), np.uint8)
    m[0:5, 0:5] = 255  # 25 pixels < 32
    Image.fromarray(m).save(view_dir / "mask.png")
    _expect(view_dir, "depth.png", "valid depth points", "32")


def test_mask_without_depth(view_dir: Path) -> None:
    Image.fromarray(np.zeros((H, W), np.uint16)).save(view_dir / "depth.png")  # all missing
    _expect(view_dir, "depth.png", "only 0 valid depth points")


@pytest.mark.parametrize(
    "cam_K, fragment",
    [
        ([80.0, 0, 31.5, 0, float("nan"), 23.5, 0, 0, 1], "NaN"),
        ([80.0, 0, 31.5, 0, float("inf"), 23.5, 0, 0, 1], "NaN or inf"),
        ([-80.0, 0, 31.5, 0, 82.0, 23.5, 0, 0, 1], "focal lengths must be positive"),
        ([0.0, 0, 31.5, 0, 82.0, 23.5, 0, 0, 1], "focal lengths must be positive"),
        ([80.0, 0, -1.0, 0, 82.0, 23.5, 0, 0, 1], "principal point"),
        ([80.0, 0, 31.5, 0, 82.0, 23.5], "9 numbers"),
    ],
)
def test_bad_intrinsics(view_dir: Path, cam_K: list, fragment: str) -> None:
    # json writes NaN/Infinity literals, which Python's json module reads back
    (view_dir / "camera.json").write_text(json.dumps({"cam_K": cam_K, "depth_scale": 0.1}))
    _expect(view_dir, "camera.json", fragment)


def test_depth_scale_missing(view_dir: Path) -> None:
    (view_dir / "camera.json").write_text(json.dumps({"cam_K": K.reshape(-1).tolist()}))
    _expect(view_dir, "camera.json", "depth_scale missing")


def test_depth_scale_not_positive(view_dir: Path) -> None:
    (view_dir / "camera.json").write_text(json.dumps({"cam_K": K.reshape(-1).tolist(), "depth_scale": 0}))
    _expect(view_dir, "camera.json", "depth_scale")


def test_camera_json_invalid(view_dir: Path) -> None:
    (view_dir / "camera.json").write_text("{cam_K: oops")
    _expect(view_dir, "camera.json", "invalid JSON")


def test_8bit_depth(view_dir: Path) -> None:
    Image.fromarray(np.full((H, W), 200, np.uint8)).save(view_dir / "depth.png")
    _expect(view_dir, "depth.png", "8-bit depth", "16-bit")


def test_float_depth(view_dir: Path) -> None:
    # a float32 TIFF under the depth.png name: the reader looks at the content, not the suffix
    Image.fromarray(np.full((H, W), 700.5, np.float32)).save(view_dir / "depth.png", format="TIFF")
    _expect(view_dir, "depth.png", "floating-point depth", "16-bit")


def test_rgb_depth_png(view_dir: Path) -> None:
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(view_dir / "depth.png")
    _expect(view_dir, "depth.png", "16-bit")


def test_corrupt_png(view_dir: Path) -> None:
    (view_dir / "depth.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    _expect(view_dir, "depth.png", "cannot read image")


def test_nan_depth_in_memory() -> None:
    v = _synthetic_view()
    v.depth[12, 25] = np.nan
    with pytest.raises(InputError, match=r"depth: depth contains 1 NaN/inf"):
        v.validate()
    v = _synthetic_view()
    v.depth[12, 25] = np.inf
    with pytest.raises(InputError, match="NaN/inf"):
        v.validate()


def test_in_memory_errors_name_the_array() -> None:
    v = _synthetic_view()
    v.mask = np.zeros((H, W), bool)
    with pytest.raises(InputError, match=r"^mask: mask is empty"):
        v.validate()
    v = _synthetic_view()
    v.K = np.array([[80.0, 0, 31.5], [0, 82.0, 23.5], [0, 0, 0]])
    with pytest.raises(InputError, match=r"^K: not a pinhole"):
        v.validate()
    v = _synthetic_view()
    v.rgb = v.rgb.astype(np.float32)
    with pytest.raises(InputError, match=r"^rgb: rgb must be uint8"):
        v.validate()
    v = _synthetic_view()
    v.mask = np.ones((H, W + 1), bool)
    with pytest.raises(InputError, match="differs"):
        v.validate()


def test_bad_pose_file(view_dir: Path) -> None:
    (view_dir / "reference_pose.json").write_text(json.dumps({"T_cam_model": [[1, 0, 0], [0, 1, 0]]}))
    _expect(view_dir, "reference_pose.json", "4x4")
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    (view_dir / "reference_pose.json").write_text(json.dumps({"T_cam_model": bad.tolist()}))
    _expect(view_dir, "reference_pose.json", "not a rotation")


def test_read_depth_scales(view_dir: Path) -> None:
    raw = np.asarray(Image.open(view_dir / "depth.png"))
    np.testing.assert_allclose(read_depth(view_dir / "depth.png", 0.1), raw * np.float32(0.1))


def test_bop_view_real(ycbv_root: Path) -> None:
    from cogpose.data.bop import BopDataset  # views sit below the BOP reader: the reader makes the view

    v = BopDataset(ycbv_root).view(1, 7, 2)
    assert v.rgb.shape == (480, 640, 3) and v.depth.shape == (480, 640)
    assert v.scene_id == 1 and v.im_id == 7 and v.gt_id == 2 and v.obj_id is not None
    assert v.pose is not None and v.num_valid_points() > 1000
    assert 300 < float(np.median(v.depth[v.mask & (v.depth > 0)])) < 2000  # mm, a tabletop scene
