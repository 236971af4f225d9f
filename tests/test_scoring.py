"""BOP19 scoring rules on a small synthetic BOP dataset written to tmp_path (no shared data needed)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cogpose.errors import InputError
from cogpose.eval.results_io import Estimate, write_results
from cogpose.eval.scoring import (
    BopGroundTruth,
    ErrorRecord,
    match_poses,
    per_object_markdown,
    score_estimates,
    score_results_file,
)

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
BOX = np.array([40.0, 20.0, 10.0])


def _rotz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def _rotx(deg):
    a = math.radians(deg)
    return np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


R0 = _rotz(20) @ _rotx(30)
GT = {  # image -> list of (obj_id, R, t, visib_fract)
    1: [
        (1, R0, np.array([-100.0, 0, 800]), 0.9),  # gt 0: A
        (1, _rotz(70) @ R0, np.array([100.0, 0, 800]), 0.8),  # gt 1: B
        (2, R0, np.array([0.0, -80, 800]), 0.7),  # gt 2: C (symmetric object)
        (1, R0, np.array([0.0, 80, 800]), 0.05),  # gt 3: D, under 10 % visible -> not a target
    ],
    2: [(1, _rotz(-40) @ R0, np.array([10.0, 20, 700]), 1.0)],  # gt 0: E
}
TARGETS = [
    {"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
    {"scene_id": 1, "im_id": 1, "obj_id": 2, "inst_count": 1},
    {"scene_id": 1, "im_id": 2, "obj_id": 1, "inst_count": 1},
]


def _box_mesh(size):
    g = np.stack(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij"), -1).reshape(-1, 3) * size / 2
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # fmt: skip
    return g, np.array(faces)


def _write_ply(path: Path, verts, faces):
    lines = ["ply", "format ascii 1.0", f"element vertex {len(verts)}", "property float x", "property float y",
             "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{x:.6f}" for x in v) for v in verts]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")


def make_dataset(root: Path, width: int = 640, with_depth: bool = False) -> Path:
    (root / "models_eval").mkdir(parents=True)
    info = {}
    for obj_id, size in ((1, BOX), (2, BOX * [1.5, 1, 1])):
        v, f = _box_mesh(size)
        _write_ply(root / "models_eval" / f"obj_{obj_id:06d}.ply", v, f)
        info[str(obj_id)] = {"diameter": float(np.linalg.norm(size))}
    flip = np.eye(4)
    flip[:3, :3] = _rotz(180)
    info["2"]["symmetries_discrete"] = [flip.reshape(-1).tolist()]
    (root / "models_eval" / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps({"width": width, "height": 480}))
    sdir = root / "test" / "000001"
    sdir.mkdir(parents=True)
    scene_gt, scene_info, scene_cam = {}, {}, {}
    for im, gts in GT.items():
        scene_gt[str(im)] = [{"obj_id": o, "cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist()}
                             for o, R, t, _ in gts]  # fmt: skip
        scene_info[str(im)] = [{"visib_fract": v} for *_, v in gts]
        scene_cam[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
    (sdir / "scene_gt.json").write_text(json.dumps(scene_gt))
    (sdir / "scene_gt_info.json").write_text(json.dumps(scene_info))
    (sdir / "scene_camera.json").write_text(json.dumps(scene_cam))
    (root / "test_targets_bop19.json").write_text(json.dumps(TARGETS))
    if with_depth:
        from PIL import Image

        from cogpose.eval.renderer import DepthRenderer

        ren = DepthRenderer(width, 480)
        for obj_id in (1, 2):
            ren.add_object(obj_id, root / "models_eval" / f"obj_{obj_id:06d}.ply")
        (sdir / "depth").mkdir()
        for im, gts in GT.items():
            depth = np.full((480, width), 1500.0)  # a wall behind the objects
            for o, R, t, _ in gts:
                d = ren.render(o, R, t, K)
                depth = np.where((d > 0) & (d < depth), d, depth)
            Image.fromarray(np.round(depth / 0.1).astype(np.uint16)).save(sdir / "depth" / f"{im:06d}.png")
    return root


def _gt_estimates(score=1.0):
    return [Estimate(1, im, o, score, R, t, 0.1) for im, gts in GT.items() for g, (o, R, t, v) in enumerate(gts)
            if not (im == 1 and g == 3)]  # fmt: skip


@pytest.fixture
def dataset(tmp_path):
    return BopGroundTruth.load(make_dataset(tmp_path / "synth"))


def test_gt_estimates_score_one(dataset):
    s = score_estimates(dataset, _gt_estimates(), ["mssd", "mspd"])
    assert s["AR_MSSD"] == 1.0 and s["AR_MSPD"] == 1.0
    assert s["AR"] is None and s["AR_mean_of_computed"] == 1.0
    assert s["n_targets"] == 4 and s["n_valid_gt"] == 4
    assert s["per_object"]["1"]["n_targets"] == 3 and s["per_object"]["2"]["AR"] == 1.0
    assert s["time_per_image"] == pytest.approx(0.1)


def test_only_top_inst_count_estimates_are_evaluated(dataset):
    ests = [e for e in _gt_estimates() if e.im_id == 1]
    o, R, t, _ = GT[2][0]
    ests.append(Estimate(1, 2, 1, 0.9, R, t + [200.0, 0, 0], 0.1))  # wrong, higher score
    ests.append(Estimate(1, 2, 1, 0.5, R, t, 0.1))  # right, but beyond inst_count = 1
    s = score_estimates(dataset, ests, ["mssd"])
    assert s["AR_MSSD"] == pytest.approx(3 / 4)
    assert s["n_estimates"] == 5 and s["n_estimates_evaluated"] == 4


def test_low_visibility_instances_are_not_targets(dataset):
    _, R_d, t_d, _ = GT[1][3]
    _, R_a, t_a, _ = GT[1][0]
    base = [e for e in _gt_estimates() if not (e.im_id == 1 and e.obj_id == 1)]
    # Exactly the invisible instance D (highest score) plus A: D counts for nothing, B stays unfound.
    ests = base + [Estimate(1, 1, 1, 0.9, R_d, t_d, 0.1), Estimate(1, 1, 1, 0.8, R_a, t_a, 0.1)]
    s = score_estimates(dataset, ests, ["mssd", "mspd"])
    assert s["AR_MSSD"] == pytest.approx(3 / 4) and s["AR_MSPD"] == pytest.approx(3 / 4)
    assert s["per_object"]["1"]["AR_MSSD"] == pytest.approx(2 / 3)


def test_mssd_recall_over_thresholds(dataset):
    diam = dataset.diameter(1)
    _, R, t, _ = GT[2][0]
    shifted = Estimate(1, 2, 1, 1.0, R, t + [0.12 * diam, 0, 0], 0.1)  # MSSD = 0.12 diameter
    ests = [e for e in _gt_estimates() if e.im_id == 1] + [shifted]
    s = score_estimates(dataset, ests, ["mssd"])
    # Correct for thresholds 0.15..0.50 (8 of 10): AR = (3 + 0.8) / 4.
    assert s["AR_MSSD"] == pytest.approx((3 + 0.8) / 4)
    assert s["recalls"]["mssd"]["0.1"] == pytest.approx(3 / 4)
    assert s["recalls"]["mssd"]["0.15"] == pytest.approx(1.0)


def test_declared_symmetry_counts_as_correct(dataset):
    _, R_c, t_c, _ = GT[1][2]
    ests = [e for e in _gt_estimates() if e.obj_id != 2] + [Estimate(1, 1, 2, 1.0, R_c @ _rotz(180), t_c, 0.1)]
    assert score_estimates(dataset, ests, ["mssd", "mspd"])["AR_MSSD"] == 1.0
    # The same flip on the non-symmetric object 1 (instance E) is wrong.
    _, R_e, t_e, _ = GT[2][0]
    ests2 = [e for e in _gt_estimates() if e.im_id == 1] + [Estimate(1, 2, 1, 1.0, R_e @ _rotz(180), t_e, 0.1)]
    assert score_estimates(dataset, ests2, ["mssd"])["AR_MSSD"] == pytest.approx(3 / 4)


def test_mspd_is_normalised_by_image_width(tmp_path):
    _, R, t, _ = GT[2][0]
    dx = 12.0 * t[2] / K[0, 0]  # about 12 px at 640 px width
    res = {}
    for width in (640, 1280):
        gt = BopGroundTruth.load(make_dataset(tmp_path / f"w{width}", width=width))
        ests = [e for e in _gt_estimates() if e.im_id == 1] + [Estimate(1, 2, 1, 1.0, R, t + [dx, 0, 0], 0.1)]
        res[width] = score_estimates(gt, ests, ["mspd"])["AR_MSPD"]
    assert res[640] == pytest.approx((3 + 0.8) / 4)  # 15..50 px
    assert res[1280] == pytest.approx((3 + 0.9) / 4)  # 6 px normalised: 10..50 px


def test_non_target_estimates_are_ignored(dataset):
    _, R, t, _ = GT[1][0]
    extra = [Estimate(1, 1, 7, 1.0, R, t, 0.1), Estimate(1, 99, 1, 1.0, R, t, 0.1)]
    s = score_estimates(dataset, _gt_estimates() + extra, ["mssd"])
    assert s["AR_MSSD"] == 1.0 and s["n_estimates"] == 6 and s["n_estimates_evaluated"] == 4


def test_greedy_matching_follows_score_order_not_the_optimum():
    # est 0 (high score) is closest to GT 0 but would also fit GT 1; est 1 only fits GT 0.
    recs = [
        ErrorRecord(1, 1, 1, 0, 0.9, {0: np.array([0.02]), 1: np.array([0.03])}),
        ErrorRecord(1, 1, 1, 1, 0.5, {0: np.array([0.04]), 1: np.array([1.0])}),
    ]
    assert match_poses(recs, 0.05, [True, True]) == {0: 0}
    # Without GT 0 being valid, est 0 takes GT 1 and est 1 finds nothing.
    assert match_poses(recs, 0.05, [False, True]) == {1: 0}
    # Errors must be strictly below the threshold.
    assert match_poses(recs, 0.02, [True, True]) == {}
    # Reversing the scores changes the outcome: est 1 takes GT 0, est 0 then GT 1.
    recs[1].score = 0.95
    assert match_poses(recs, 0.05, [True, True]) == {0: 1, 1: 0}


def test_vsd_pipeline_on_rendered_depth(tmp_path):
    pytest.importorskip("open3d")
    gt = BopGroundTruth.load(make_dataset(tmp_path / "d", with_depth=True))
    s = score_estimates(gt, _gt_estimates(), ["vsd", "mssd", "mspd"])
    assert s["AR_VSD"] == pytest.approx(1.0) and s["AR"] == pytest.approx(1.0)
    assert set(s["recalls"]["vsd"]) == {f"tau={t:.3f}" for t in np.arange(0.05, 0.51, 0.05)}
    _, R, t, _ = GT[2][0]
    far = [e for e in _gt_estimates() if e.im_id == 1] + [Estimate(1, 2, 1, 1.0, R, t + [300.0, 0, 0], 0.1)]
    assert score_estimates(gt, far, ["vsd"])["AR_VSD"] == pytest.approx(3 / 4)


def test_score_command_and_missing_depth(tmp_path, capsys):
    from cogpose.cli import main

    root = make_dataset(tmp_path / "synth")
    res = write_results(tmp_path / "gt_synth-test.csv", _gt_estimates())
    out = tmp_path / "scores.json"
    rc = main(["score", "--dataset", str(root), "--results", str(res), "--metrics", "mssd,mspd", "--out", str(out),
               "--no-progress"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "AR_MSSD: 1.0000" in printed and "AR_MSPD: 1.0000" in printed
    scores = json.loads(out.read_text())
    assert scores["AR_MSSD"] == 1.0 and scores["n_targets"] == 4
    md = out.with_suffix(".md").read_text()
    assert md.startswith("| object | targets | AR MSSD | AR MSPD | AR |") and "| **all** | 4 |" in md
    rc = main(["score", "--dataset", str(root), "--results", str(res), "--no-progress"])
    assert rc == 2
    assert "VSD needs the depth" in capsys.readouterr().err


def test_bad_inputs_raise_input_errors(tmp_path):
    root = make_dataset(tmp_path / "synth")
    with pytest.raises(InputError, match="models_dir"):
        BopGroundTruth.load(root, models_dir="nope")
    with pytest.raises(InputError, match="not found"):
        BopGroundTruth.load(root, targets_file=tmp_path / "none.json")
    gt = BopGroundTruth.load(root)
    with pytest.raises(InputError, match="unknown metric"):
        score_estimates(gt, [], ["iou"])
    assert score_estimates(gt, [], ["mssd"])["AR_MSSD"] == 0.0
    # No estimates at all: every object with targets is still listed, at 0.
    md = per_object_markdown(score_results_file(root, write_results(tmp_path / "e_synth-test.csv", []),
                                                metrics=["mssd"]))  # fmt: skip
    assert md.count("\n") == 5 and "| 1 | 3 | 0.0 | 0.0 |" in md and "| **all** | 4 | 0.0 | 0.0 |" in md
