"""Camera files (cogpose.data.camera): camera.json, ROS CameraInfo YAML, OpenCV calibration YAML/JSON.

Small files are written into tmp_path; view folders are tiny synthetic RGB-D views written with RGBDView.to_folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cogpose.data.camera import ACCEPTED_FORMATS, CAMERA_FILES, find_camera_file, read_camera_file
from cogpose.errors import InputError

pytest.importorskip("yaml")

K = np.array([[575.0, 0.0, 319.5], [0.0, 576.0, 239.5], [0.0, 0.0, 1.0]])
FLAT = ", ".join(str(x) for x in K.reshape(-1))

ROS_CALIBRATION = f"""image_width: 640
image_height: 480
camera_name: head_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [{FLAT}]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.01, -0.02, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [575.0, 0, 319.5, 0, 0, 576.0, 239.5, 0, 0, 0, 1, 0]
"""

# `rostopic echo -n 1 /camera/depth/camera_info` (ends with the document separator)
ROS_MESSAGE = f"""header:
  seq: 12
  stamp: {{secs: 1, nsecs: 2}}
  frame_id: "camera_depth_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [{FLAT}]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [575.0, 0.0, 319.5, 0.0, 0.0, 576.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: {{x_offset: 0, y_offset: 0, height: 0, width: 0, do_rectify: False}}
---
"""

# what cv2.FileStorage wrote before OpenCV 5 (the "%YAML:1.0" header PyYAML rejects)
OPENCV_YAML = f"""%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {FLAT} ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
"""


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _check(cam, fmt, size=(640, 480), depth_scale=1.0):
    np.testing.assert_allclose(cam.K, K)
    assert cam.format == fmt and (cam.width, cam.height) == (size if size else (None, None))
    assert cam.depth_scale == depth_scale


# --------------------------------------------------------------------------------------------- each format
def test_camera_json(tmp_path):
    p = _write(tmp_path, "camera.json", json.dumps({"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}))
    _check(read_camera_file(p), "camera.json", size=None, depth_scale=0.1)


def test_bop_dataset_camera_json(tmp_path):
    p = _write(tmp_path, "camera.json", json.dumps({"fx": 575.0, "fy": 576.0, "cx": 319.5, "cy": 239.5,
                                                   "width": 640, "height": 480, "depth_scale": 0.1}))
    _check(read_camera_file(p), "BOP camera.json", depth_scale=0.1)


def test_ros_camera_calibration_yaml(tmp_path):
    _check(read_camera_file(_write(tmp_path, "camera_info.yaml", ROS_CALIBRATION)), "ROS CameraInfo")


def test_ros_camera_info_message(tmp_path):
    _check(read_camera_file(_write(tmp_path, "camera_info.yaml", ROS_MESSAGE)), "ROS CameraInfo")
    ros2 = ROS_MESSAGE.replace("\nK:", "\nk:").replace("\nD:", "\nd:").replace("\nP:", "\np:")
    _check(read_camera_file(_write(tmp_path, "ros2.yaml", ros2)), "ROS CameraInfo")


def test_opencv_filestorage_yaml_with_old_header(tmp_path):
    _check(read_camera_file(_write(tmp_path, "calibration.yaml", OPENCV_YAML)), "OpenCV calibration")


def test_opencv_plain_lists(tmp_path):
    p = _write(tmp_path, "calibration.json", json.dumps({"K": K.tolist(), "depth_scale": 0.25}))
    _check(read_camera_file(p), "OpenCV calibration", size=None, depth_scale=0.25)
    p = _write(tmp_path, "calibration.yml", f"camera_matrix: [{FLAT}]\nwidth: 640\nheight: 480\n")
    _check(read_camera_file(p), "OpenCV calibration")


def test_files_written_by_cv2_filestorage(tmp_path):
    cv2 = pytest.importorskip("cv2")
    for name in ("calibration.yaml", "calibration.json"):
        fs = cv2.FileStorage(str(tmp_path / name), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 640)
        fs.write("image_height", 480)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", np.zeros((1, 5)))
        fs.release()
        _check(read_camera_file(tmp_path / name), "OpenCV calibration")


# --------------------------------------------------------------------------------------------- bad files
@pytest.mark.parametrize(
    "name, text, needle",
    [
        ("calibration.yaml", "camera_matrix: [1, 2\n  : :", "invalid YAML"),
        ("calibration.json", "{\"K\": [1, 2,", "invalid JSON"),
        ("camera_info.yaml", "just a string\n", "expected a mapping"),
        ("calibration.yaml", "focal: 500\nprincipal: [320, 240]\n", "no intrinsics found"),
        ("calibration.yaml", "camera_matrix: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: d\n  data: [1]\n", "4x4"),
        ("camera_info.yaml", "K: [575.0, 0.0, 319.5, 0.0, 575.0, 239.5]\n", "9 numbers"),
        ("camera_info.yaml", "K: [a, b, c, d, e, f, g, h, i]\n", "numbers"),
        ("camera_info.yaml", f"K: [{FLAT}]\nwidth: wide\nheight: 480\n", "width is not a number"),
    ],
)
def test_malformed_files_name_the_accepted_formats(tmp_path, name, text, needle):
    p = _write(tmp_path, name, text)
    with pytest.raises(InputError) as exc:
        read_camera_file(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and needle in msg, msg
    assert ACCEPTED_FORMATS in msg


def test_bad_intrinsics_values(tmp_path):
    bad = K.copy()
    bad[0, 0] = -1
    p = _write(tmp_path, "camera_info.yaml", f"K: [{', '.join(map(str, bad.reshape(-1)))}]\n")
    with pytest.raises(InputError, match="focal lengths must be positive"):
        read_camera_file(p)
    p = _write(tmp_path, "calibration.json", json.dumps({"K": K.tolist(), "depth_scale": -1}))
    with pytest.raises(InputError, match="depth_scale must be a positive"):
        read_camera_file(p)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_camera_file(tmp_path / "camera_info.yaml")


# --------------------------------------------------------------------------------------------- view folders
def _view_folder(tmp_path: Path) -> Path:
    from cogpose.data.views import RGBDView

    h, w = 48, 64
    depth = np.full((h, w), 600.0, np.float32)
    mask = np.zeros((h, w), bool)
    mask[10:40, 10:50] = True
    k = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
    rgb = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    root = RGBDView(rgb=rgb, depth=depth, K=k, mask=mask).to_folder(tmp_path / "view", depth_scale=1.0)
    (root / "camera.json").unlink()
    return root


def test_view_folder_with_a_ros_camera_file(tmp_path):
    from cogpose.data.views import RGBDView

    root = _view_folder(tmp_path)
    _write(root, "camera_info.yaml", "width: 64\nheight: 48\nK: [60.0, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1]\n")
    assert find_camera_file(root) == root / "camera_info.yaml"
    v = RGBDView.from_folder(root)
    assert v.K[0, 0] == 60.0 and np.allclose(v.depth[v.mask], 600.0)  # depth_scale 1.0: the PNG holds mm
    # an explicit camera file wins over the folder's
    other = _write(tmp_path, "calib.json", json.dumps({"camera_matrix": [[70.0, 0, 31.5], [0, 70.0, 23.5], [0, 0, 1]]}))
    assert RGBDView.from_folder(root, camera=other).K[0, 0] == 70.0


def test_view_folder_camera_size_must_match(tmp_path):
    from cogpose.data.views import RGBDView

    root = _view_folder(tmp_path)
    _write(root, "calibration.yaml", OPENCV_YAML)  # says 640x480, the images are 64x48
    with pytest.raises(InputError, match="640x480 image but .*depth.png is 64x48"):
        RGBDView.from_folder(root)


def test_view_folder_without_any_camera_file(tmp_path):
    from cogpose.data.views import RGBDView

    root = _view_folder(tmp_path)
    with pytest.raises(InputError) as exc:
        RGBDView.from_folder(root)
    msg = str(exc.value)
    assert "camera.json: file not found" in msg and all(n in msg for n in CAMERA_FILES[1:])


def test_cli_estimate_takes_camera_files(capsys, tmp_path):
    from cogpose.cli import main

    root = _view_folder(tmp_path)
    bad = _write(tmp_path, "cam.yaml", "nothing: here\n")
    code = main(["estimate", "--query", str(root), "--reference", str(root), "--device", "cpu",
                 "--query-camera", str(bad)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cam.yaml: no intrinsics found" in err[0] and "ROS CameraInfo" in err[0]
