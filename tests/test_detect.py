"""Finding the reference's object in a scene (cogpose.detect, `cogpose detect`, estimate without a query mask).

The scenes are rendered here (cogpose.detect.synthetic: procedural objects on a table, the synth ray caster with
its sensor noise): the target, a look-alike of it (its own mesh and texture at 0.6 x the size) and two other
objects; the reference shows the target alone from another side. The real-data tests use
../shared/data/ycbv_real and skip when it is absent.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cogpose.cli import main
from cogpose.errors import InputError

pytest.importorskip("scipy")
pytest.importorskip("pycocotools")
pytestmark = pytest.mark.usefixtures("one_thread")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def present():
    pytest.importorskip("open3d")
    from cogpose.detect.synthetic import table_objects_scene

    return table_objects_scene(seed=0, target_present=True)


@pytest.fixture(scope="module")
def absent():
    pytest.importorskip("open3d")
    from cogpose.detect.synthetic import table_objects_scene

    return table_objects_scene(seed=0, target_present=False)


@pytest.fixture(scope="module")
def detector():
    from cogpose.detect import Detector

    return Detector()


@pytest.fixture()
def folders(present, absent, tmp_path):
    """Scene folders without mask.png, and the reference folder with its mask."""
    out = {"reference": present.reference.to_folder(tmp_path / "reference")}
    for name, sc in (("present", present), ("absent", absent)):
        root = sc.scene.with_mask(np.ones(sc.scene.shape, bool)).to_folder(tmp_path / name)
        (root / "mask.png").unlink()
        out[name] = root
    return out


# --------------------------------------------------------------------------------------------- the detector
def test_target_told_from_lookalike_of_another_size(present, detector):
    dets = detector.detect(present.scene, present.reference, top_k=3)
    assert 1 <= len(dets) <= 3
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    best = dets[0].mask(present.scene.shape)
    assert _iou(best, present.target_mask) > 0.7
    assert _iou(best, present.lookalike_mask) < 0.05
    assert detector.found(dets)
    # the look-alike (same colours and shape) is a candidate, but its size gives it away
    look = [d for d in dets if _iou(d.mask(present.scene.shape), present.lookalike_mask) > 0.5]
    for d in look:
        assert d.score < dets[0].score and d.cues["size"] < dets[0].cues["size"]
    # without the size cue, the look-alike's score rises towards the target's (what the size cue prevents)
    from cogpose.detect import Detector

    no_size = Detector({"weights": {"size": 0.0}}, backbone=detector.backbone).detect(present.scene, present.reference)
    gap_no_size = no_size[0].score - max([d.score for d in no_size[1:]
                                          if _iou(d.mask(present.scene.shape), present.lookalike_mask) > 0.5] or [0.0])
    gap = dets[0].score - max([d.score for d in look] or [0.0])
    assert gap > gap_no_size


def test_detections_are_bop_json(present, detector, tmp_path):
    from cogpose.data.detections import load_detections, save_detections

    dets = detector.detect(present.scene, present.reference, top_k=2)
    path = save_detections(tmp_path / "det.json", dets)
    back = load_detections(path)
    assert len(back) == len(dets)
    for d, e in zip(dets, back):
        m = e.mask(present.scene.shape)
        assert np.array_equal(m, d.mask(present.scene.shape))
        ys, xs = np.nonzero(m)
        assert list(e.bbox) == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        assert e.score == pytest.approx(d.score) and e.time > 0
        assert e.obj_id == present.reference.obj_id


def test_absent_object_is_not_found(absent, detector):
    from cogpose.detect import ObjectNotFound, mask_query

    dets = detector.detect(absent.scene, absent.reference, top_k=3)
    assert not detector.found(dets)
    assert dets[0].score < detector.conf["threshold"]
    with pytest.raises(ObjectNotFound, match="not found in the scene"):
        mask_query(None, absent.scene.with_mask(np.zeros(absent.scene.shape, bool)), absent.reference, detector)


def test_mask_query_keeps_a_given_mask_and_detects_otherwise(present, detector):
    from cogpose.detect import mask_query

    assert mask_query(None, present.scene, present.reference, detector) is present.scene
    q = mask_query(None, present.scene.with_mask(np.zeros(present.scene.shape, bool)), present.reference, detector)
    assert _iou(q.mask, present.target_mask) > 0.7
    assert q.sources["mask"].startswith("detected from the reference")
    assert q.detection.summary()["score"] == pytest.approx(q.detection.score)


# --------------------------------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_input(present, detector):
    scene_no_depth = present.scene.with_mask(present.scene.mask)
    scene_no_depth.depth = np.zeros_like(scene_no_depth.depth)
    with pytest.raises(InputError, match="no usable depth"):
        detector.detect(scene_no_depth, present.reference)
    ref_no_mask = present.reference.with_mask(np.zeros(present.reference.shape, bool))
    with pytest.raises(InputError, match="reference needs its object mask"):
        detector.detect(present.scene, ref_no_mask)
    with pytest.raises(InputError, match="top_k"):
        detector.detect(present.scene, present.reference, top_k=0)
    from cogpose.detect import Detector

    with pytest.raises(InputError, match="unknown key 'weigths'"):
        Detector({"weigths": {}})


def test_cli_bad_inputs(folders, tmp_path, capsys):
    (folders["absent"] / "depth.png").unlink()
    rc = main(["detect", "--scene", str(folders["absent"]), "--reference", str(folders["reference"]),
               "--out", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "depth.png: file not found" in err and "needs its depth" in err
    (folders["reference"] / "mask.png").unlink()
    rc = main(["detect", "--scene", str(folders["present"]), "--reference", str(folders["reference"]),
               "--out", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert rc == 2 and f"{folders['reference'] / 'mask.png'}: file not found" in err
    assert not (tmp_path / "d.json").exists()


# --------------------------------------------------------------------------------------------- the commands
def test_cli_detect_present_and_absent(folders, present, tmp_path, capsys):
    from cogpose.data.detections import load_detections

    out, vis = tmp_path / "det.json", tmp_path / "det.png"
    rc = main(["detect", "--scene", str(folders["present"]), "--reference", str(folders["reference"]),
               "--out", str(out), "--top", "2", "--vis", str(vis)])
    text = capsys.readouterr().out
    assert rc == 0 and "found: best score" in text
    dets = load_detections(out)
    assert len(dets) == 2 and _iou(dets.for_image(0, 0)[0].mask(present.scene.shape), present.target_mask) > 0.7
    from PIL import Image

    assert Image.open(vis).size[1] == present.scene.shape[0]
    rc = main(["detect", "--scene", str(folders["absent"]), "--reference", str(folders["reference"]),
               "--out", str(tmp_path / "absent.json")])
    cap = capsys.readouterr()
    assert rc == 1 and "not found" in cap.err and str(folders["absent"]) in cap.err
    assert len(json.loads((tmp_path / "absent.json").read_text())) >= 1  # the ranked candidates are still written


def test_estimate_without_query_mask_detects_first(folders, present, tmp_path, capsys):
    out = tmp_path / "pose.json"
    rc = main(["estimate", "--query", str(folders["present"]), "--reference", str(folders["reference"]),
               "--out", str(out), "--points", "256,64", "--device", "cpu"])
    cap = capsys.readouterr()
    assert rc == 0 and "query mask: detected from the reference" in cap.out
    doc = json.loads(out.read_text())
    assert doc["query_mask"].startswith("detected from the reference") and doc["detection"]["score"] > 0.5


def test_estimator_api_detects_a_query_without_mask(present, detector):
    from cogpose.estimator import PoseEstimator

    est = PoseEstimator.from_pretrained(device="cpu", n_fine=256, n_coarse=64)
    q = present.scene.with_mask(np.zeros(present.scene.shape, bool))
    res = est.estimate(q, present.reference)
    assert res.extra["detection"]["score"] >= detector.conf["threshold"]
    assert np.all(np.isfinite(res.R)) and len(res.points_query) == 256


# --------------------------------------------------------------------------------------------- real data
@pytest.mark.data
def test_ycbv_detection_and_eval_masks_detect(ycbv_root, tmp_path):
    """Two protocol targets of ycbv_real: found (IoU >= 0.5 with the visible GT mask), and `--masks detect` in the
    evaluation runner gives the detected masks to the method (a GT-pose method, so only the masks are tested)."""
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import make_pairs, relative_pose
    from cogpose.eval import runner

    ds = BopDataset(ycbv_root)
    ps = make_pairs(ds, progress=False)
    seen = []

    class GtPose:
        name = "gt_pose"

        def estimate(self, query, reference):
            T = relative_pose(query.pose, reference.pose)
            seen.append(query.mask.copy())
            return type("R", (), {"R": T[:3, :3], "t": T[:3, 3], "score": 1.0})()

    res = runner.evaluate(ycbv_root, GtPose(), tmp_path / "ev", pairs=ps, masks="detect", limit=2, progress=False,
                          metrics=["mssd"])
    assert res.scores["n_failed"] == 0 and res.scores["masks"] == "detect"
    rows = [json.loads(x) for x in (tmp_path / "ev" / "journal.jsonl").read_text().splitlines()]
    assert len(rows) >= 2 and all(r["detection_iou"] >= 0.5 and r["detection_time"] > 0 for r in rows)
    for r, m in zip(rows, seen):
        q = r["query"]
        gt = ds.load_mask(q["scene_id"], q["im_id"], q["gt_id"])
        assert _iou(m, gt) == pytest.approx(r["detection_iou"]) and not np.array_equal(m, gt)
