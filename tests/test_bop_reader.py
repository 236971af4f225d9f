"""BopDataset on real YCB-Video / LM-O data, and BOP detection files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cogpose.data.bop import BopDataset
from cogpose.data.detections import Detection, decode_segmentation, encode_mask, load_detections, mask_iou, save_detections
from cogpose.errors import InputError


@pytest.fixture(scope="module")
def ycbv(ycbv_root: Path) -> BopDataset:
    return BopDataset(ycbv_root)


pytestmark = pytest.mark.data


def test_depth_lies_on_gt_posed_model(ycbv: BopDataset) -> None:
    """Every GT instance: back-projected masked depth is on the GT-posed model surface (median < 10 mm)."""
    from scipy.spatial import cKDTree

    instances = ycbv.instances()
    assert len(instances) == 52
    medians = []
    for inst in instances:
        v = ycbv.view(inst.scene_id, inst.im_id, inst.gt_id, mask="visib")
        pts, _ = v.points()
        model_cam = v.model_points_in_camera(ycbv.model_points(inst.obj_id))
        d, _ = cKDTree(model_cam).query(pts)
        medians.append(float(np.median(d)))
        assert medians[-1] < 10.0, (inst, medians[-1])
    # negative control: the same clouds against a pose shifted by 3 cm are far off
    v = ycbv.view(instances[0].scene_id, instances[0].im_id, instances[0].gt_id)
    pts, _ = v.points()
    shifted = v.model_points_in_camera(ycbv.model_points(v.obj_id)) + np.array([30.0, 0.0, 0.0])
    assert np.median(cKDTree(shifted).query(pts)[0]) > 10.0


def test_masks_and_metadata(ycbv: BopDataset) -> None:
    assert ycbv.split == "test" and ycbv.scene_ids == [0, 1, 2]
    assert ycbv.image_ids(0) == [1, 7, 13, 20]
    K, s = ycbv.camera(0, 1)
    np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [1066.778, 1067.487, 312.9869, 241.3109])
    assert s == pytest.approx(0.1)
    for g in ycbv.gt(2, 7):
        full = ycbv.load_mask(2, 7, g["gt_id"], visib=False)
        vis = ycbv.load_mask(2, 7, g["gt_id"], visib=True)
        assert vis.sum() > 0 and not (vis & ~full).any()  # mask_visib is inside mask (README)
    info = ycbv.gt_info(0, 1)
    assert len(info) == len(ycbv.gt(0, 1)) and 0.0 <= info[1]["visib_fract"] <= 1.0
    v = ycbv.view(0, 1, 1, mask="full")
    assert v.mask.sum() > ycbv.view(0, 1, 1).mask.sum()  # the mug is partly occluded (visib 0.81)


def test_models_targets_symmetries(ycbv: BopDataset) -> None:
    assert ycbv.obj_ids == list(range(1, 22))
    assert ycbv.diameter(1) == pytest.approx(172.062635)
    assert len(ycbv.models_info[1]["symmetries_continuous"]) == 1
    assert len(ycbv.symmetries(2)) == 1  # cracker box: identity only
    syms = ycbv.symmetries(16)
    assert len(syms) == 1 + 7  # identity + 7 declared discrete symmetries of the wood block
    verts = ycbv.model_points(16)
    assert verts.shape[1] == 3 and ycbv.model_path(16).name == "obj_000016.ply"
    targets = ycbv.targets()
    assert len(targets) == 52 and all(t["inst_count"] == 1 for t in targets)


def test_lazy_loading(ycbv_root: Path) -> None:
    ds = BopDataset(ycbv_root)
    assert ds._scene_cache == {} and ds._models_info is None
    ds.gt(1, 7)
    assert set(ds._scene_cache) == {(1, "gt")}
    ds.camera(1, 7)
    assert set(ds._scene_cache) == {(1, "gt"), (1, "camera")}


def test_split_folder_as_root(ycbv_root: Path) -> None:
    ds = BopDataset(ycbv_root / "test")
    assert ds.split == "test" and ds.root == ycbv_root and ds.models_dir == ycbv_root / "models"


def test_lmo_partial_files(lmo_root: Path) -> None:
    ds = BopDataset(lmo_root)
    assert len(ds.image_ids(2)) == 200
    assert ds.has_files(2, 3, 0) and not ds.has_files(2, 96, 0)  # only image 3 has depth
    v = ds.view(2, 3, 1)  # obj 5 of the SAM-6D example frame
    assert v.obj_id == 5 and v.num_valid_points() > 3000
    with pytest.raises(InputError, match=r"depth/000096\.png: file not found"):
        ds.view(2, 96, 0)


def test_errors(ycbv_root: Path, tmp_path: Path) -> None:
    ds = BopDataset(ycbv_root)
    with pytest.raises(InputError, match="no gt_id 9"):
        ds.view(0, 1, 9)
    with pytest.raises(InputError, match="scene 7 not found"):
        ds.gt(7, 1)
    with pytest.raises(InputError, match="no image 2"):
        ds.gt(0, 2)
    with pytest.raises(InputError, match="obj_000099.ply"):
        ds.model_path(99)
    with pytest.raises(InputError, match="not found"):
        BopDataset(tmp_path / "missing")
    with pytest.raises(InputError, match="no BOP split"):
        BopDataset(tmp_path)
    with pytest.raises(InputError, match="mask: expected"):
        ds.view(0, 1, 0, mask="amodal")


# ---------------------------------------------------------------------------------------------- detections
def _uncompressed_rle(mask: np.ndarray) -> dict:
    flat = mask.astype(np.uint8).flatten(order="F")
    counts, cur, run = [], 0, 0
    for x in flat:
        if x == cur:
            run += 1
        else:
            counts.append(run)
            cur, run = x, 1
    counts.append(run)
    return {"counts": [int(c) for c in counts], "size": list(mask.shape)}


def test_rle_round_trip() -> None:
    rng = np.random.default_rng(0)
    m = rng.random((37, 51)) < 0.3
    np.testing.assert_array_equal(decode_segmentation(encode_mask(m)), m)
    np.testing.assert_array_equal(decode_segmentation(_uncompressed_rle(m)), m)
    with pytest.raises(InputError, match="differs"):
        decode_segmentation(encode_mask(m), shape=(10, 10))
    with pytest.raises(InputError, match="counts"):
        decode_segmentation({"size": [3, 3]})


def test_detections_matching(ycbv: BopDataset, tmp_path: Path) -> None:
    gts = ycbv.gt(2, 7)
    masks = {g["gt_id"]: ycbv.load_mask(2, 7, g["gt_id"]) for g in gts}
    entries = []
    for g in gts:
        m = masks[g["gt_id"]]
        ys, xs = np.nonzero(m)
        seg = encode_mask(m) if g["gt_id"] % 2 else _uncompressed_rle(m)
        entries.append({"scene_id": 2, "image_id": 7, "category_id": g["obj_id"], "score": 0.5,
                        "bbox": [int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1],
                        "segmentation": seg, "time": 0.25})
    # a wrong, higher-scoring detection of the first object: a shifted copy of its mask
    wrong = np.roll(masks[0], 80, axis=1)
    entries.append({"scene_id": 2, "image_id": 7, "category_id": gts[0]["obj_id"], "score": 0.9,
                    "bbox": [0, 0, 10, 10], "segmentation": encode_mask(wrong), "time": 0.25})
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(entries))
    dets = load_detections(path)
    assert len(dets) == len(gts) + 1 and dets.images() == [(2, 7)]
    assert dets.image_time(2, 7) == pytest.approx(0.25)
    obj0 = gts[0]["obj_id"]
    # by score: the wrong one; by mask IoU with the GT: the right one
    assert dets.match(2, 7, obj0).score == pytest.approx(0.9)
    best = dets.match(2, 7, obj0, gt_mask=masks[0])
    assert best.score == pytest.approx(0.5)
    assert mask_iou(best.mask(masks[0].shape), masks[0]) == pytest.approx(1.0)
    assert dets.match(2, 7, obj0, gt_mask=masks[0], exclude=[best.index]).score == pytest.approx(0.9)
    assert dets.match(2, 7, obj0, gt_mask=masks[0], min_iou=0.5, exclude=[best.index]) is None
    for g in gts:
        d = dets.match(2, 7, g["obj_id"], gt_mask=masks[g["gt_id"]])
        np.testing.assert_array_equal(d.mask(), masks[g["gt_id"]])
    assert [d.score for d in dets.top_k(2, 7, obj0, 2)] == [0.9, 0.5]
    assert dets.match(0, 1, obj0) is None
    # detection masks plug into a view
    v = ycbv.view(2, 7, 0, mask=best.mask())
    assert v.mask.sum() == masks[0].sum()
    # save / load round trip
    out = save_detections(tmp_path / "again.json", dets)
    again = load_detections(out, min_score=0.6)
    assert len(again) == 1 and again.for_image(2, 7)[0].obj_id == obj0


def test_detections_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "d.json"
    with pytest.raises(InputError, match="not found"):
        load_detections(p)
    p.write_text("{not json")
    with pytest.raises(InputError, match="invalid JSON"):
        load_detections(p)
    p.write_text(json.dumps([{"scene_id": 1, "category_id": 2}]))
    with pytest.raises(InputError, match="entry 0 lacks 'im_id'"):
        load_detections(p)
    p.write_text(json.dumps({"a": 1}))
    with pytest.raises(InputError, match="JSON list"):
        load_detections(p)
    d = Detection(1, 2, 3, 0.5, np.array([2.0, 3.0, 4.0, 5.0]))
    m = d.mask((10, 12))
    assert m.sum() == 20 and m[3:8, 2:6].all()
