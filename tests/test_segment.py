"""Masks from a prompt (cogpose.data.segment, `cogpose segment`, `cogpose estimate --query-box ...`).

The scene is the package's own demo pair (cogpose.demo_scene: a procedural object on a textured table, rendered by
the synth ray caster with the sensor noise model), whose visible GT masks are exact. The real-data test measures
the box prompts on ../shared/data/ycbv_real (skips when absent).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cogpose.cli import main
from cogpose.errors import InputError

pytest.importorskip("scipy")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


@pytest.fixture(scope="module")
def demo():
    pytest.importorskip("open3d")
    pytest.importorskip("cv2")
    from cogpose.demo_scene import make_demo_pair

    return make_demo_pair(seed=0, which="procedural")


@pytest.fixture()
def folders(demo, tmp_path):
    """The demo views as folders WITHOUT mask.png (the user has no segmenter)."""
    out = {}
    for role, view in (("query", demo.query), ("reference", demo.reference)):
        root = view.to_folder(tmp_path / role)
        (root / "mask.png").unlink()
        out[role] = root
    return out


# --------------------------------------------------------------------------------------------- the segmenter
@pytest.mark.parametrize("role", ["query", "reference"])
def test_box_from_gt_box_matches_visible_mask(demo, role):
    from cogpose.data.segment import segment_box

    view = getattr(demo, role)
    seg = segment_box(view.depth, view.K, _bbox(view.mask))
    assert seg.mask.shape == view.mask.shape and seg.mask.dtype == np.bool_
    assert _iou(seg.mask, view.mask) > 0.85
    assert seg.plane is not None and seg.plane.d > 0  # the table, normal towards the camera
    assert seg.info["depth_pixels"] <= seg.info["pixels"]


@pytest.mark.parametrize("role", ["query", "reference"])
def test_point_on_object_matches_visible_mask(demo, role):
    from cogpose.data.segment import interior_point, segment_point

    view = getattr(demo, role)
    seg = segment_point(view.depth, view.K, interior_point(view.mask, view.depth))
    assert _iou(seg.mask, view.mask) > 0.85


def test_a_loose_box_still_finds_the_object(demo):
    from cogpose.data.segment import segment_box

    v = demo.query
    x0, y0, x1, y1 = _bbox(v.mask)
    seg = segment_box(v.depth, v.K, (x0 - 25, y0 - 25, x1 + 25, y1 + 25))
    assert _iou(seg.mask, v.mask) > 0.85


def test_holes_are_closed_without_inventing_depth(demo):
    from cogpose.data.segment import segment_box

    v = demo.query
    depth = v.depth.copy()
    u, w = (np.asarray(_bbox(v.mask)).reshape(2, 2).sum(0) // 2)  # box centre
    yy, xx = np.mgrid[: depth.shape[0], : depth.shape[1]]
    hole = ((xx - u) ** 2 + (yy - w) ** 2 <= 16) & v.mask
    depth[hole] = 0.0
    before = depth.copy()
    seg = segment_box(depth, v.K, _bbox(v.mask))
    np.testing.assert_array_equal(depth, before)  # the input is untouched
    assert seg.mask[hole].all()  # the zero-depth hole is inside the mask
    added = seg.mask & (depth == 0)
    assert seg.info["holes_closed"] == int(added.sum())
    # pixels WITH depth never come from the closing: all of them are object (or its rim) pixels
    assert (seg.mask & (depth > 0) & ~v.mask).sum() <= 0.01 * v.mask.sum()


def test_results_are_deterministic(demo):
    from cogpose.data.segment import segment_box

    v = demo.reference
    a = segment_box(v.depth, v.K, _bbox(v.mask))
    b = segment_box(v.depth, v.K, _bbox(v.mask))
    np.testing.assert_array_equal(a.mask, b.mask)


# --------------------------------------------------------------------------------------------- wrong prompts
def _bad_box(demo, box, *needles, depth=None):
    from cogpose.data.segment import segment_box

    v = demo.query
    with pytest.raises(InputError) as exc:
        segment_box(v.depth if depth is None else depth, v.K, box, name="--query-box")
    msg = str(exc.value)
    assert msg.startswith("--query-box"), msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def test_empty_or_degenerate_box(demo):
    _bad_box(demo, (300, 200, 300, 260), "degenerate")
    _bad_box(demo, (300, 260, 350, 200), "degenerate")


def test_box_off_the_image(demo):
    _bad_box(demo, (700, 10, 800, 60), "outside the 640x480 image")
    _bad_box(demo, (-90, -90, -10, -10), "outside")


def test_malformed_box_text():
    from cogpose.data.segment import parse_box, parse_point

    for text in ("1,2,3", "a,b,c,d", "1,2,3,nan"):
        with pytest.raises(InputError, match="^box "):
            parse_box(text)
    with pytest.raises(InputError, match="expected 2 numbers"):
        parse_point("1,2,3")


def test_no_valid_depth_in_the_box(demo):
    depth = demo.query.depth.copy()
    depth[:100, :100] = 0.0
    _bad_box(demo, (10, 10, 90, 90), "no valid depth in the box", depth=depth)


def test_nothing_left_after_plane_removal(demo):
    # a box on the bare table, far from the object
    _bad_box(demo, (5, 380, 120, 470), "nothing left in the box once the supporting plane is removed")


def test_bad_points(demo):
    from cogpose.data.segment import segment_point

    v = demo.query
    depth = v.depth.copy()
    u, w = (np.asarray(_bbox(v.mask)).reshape(2, 2).sum(0) // 2)
    depth[w - 10:w + 11, u - 10:u + 11] = 0.0
    cases = [((700, 20), v.depth, "outside the 640x480 image"),
             ((u, w), depth, "no valid depth at the point"),
             ((20, 460), v.depth, "lies on the supporting plane")]
    for point, d, needle in cases:
        with pytest.raises(InputError) as exc:
            segment_point(d, v.K, point, name="--reference-point")
        assert str(exc.value).startswith("--reference-point") and needle in str(exc.value), str(exc.value)


def test_exactly_one_prompt(demo):
    from cogpose.data.segment import segment_depth

    v = demo.query
    with pytest.raises(InputError, match="exactly one prompt"):
        segment_depth(v.depth, v.K)
    with pytest.raises(InputError, match="exactly one prompt"):
        segment_depth(v.depth, v.K, box="1,2,30,40", point="5,5")


# --------------------------------------------------------------------------------------------- command line
def _one_error_line(capsys, argv, *needles):
    code = main(argv)
    err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith(f"cogpose {argv[0]}: error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])


def test_cli_segment_writes_a_mask(capsys, demo, folders, tmp_path):
    from PIL import Image

    out, vis = tmp_path / "o" / "mask.png", tmp_path / "o" / "vis.png"
    box = ",".join(map(str, _bbox(demo.query.mask)))
    assert main(["segment", str(folders["query"]), "--box", box, "--out", str(out), "--vis", str(vis)]) == 0
    cap = capsys.readouterr()
    assert "plane removed" in cap.out and str(out) in cap.out
    with Image.open(out) as im:
        assert im.mode == "L" and im.size == (640, 480)
        m = np.asarray(im)
    assert set(np.unique(m)) <= {0, 255}
    assert _iou(m > 0, demo.query.mask) > 0.85
    with Image.open(vis) as im:
        assert im.size == (640, 480)
    # the written mask is a valid mask.png of the folder
    from cogpose.data.views import RGBDView

    assert RGBDView.from_folder(folders["query"], mask=out).num_valid_points() > 1000


def test_cli_segment_errors(capsys, folders, tmp_path):
    q = str(folders["query"])
    out = str(tmp_path / "m.png")
    _one_error_line(capsys, ["segment", q, "--box", "10,10,5,40", "--out", out], "--box 10,10,5,40", "degenerate")
    _one_error_line(capsys, ["segment", q, "--point", "2000,10", "--out", out], "--point 2000,10", "outside")
    _one_error_line(capsys, ["segment", str(tmp_path / "nope"), "--point", "1,1", "--out", out], "not found")
    assert not Path(out).exists()


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    estimator = pytest.importorskip("cogpose.estimator")
    from cogpose.model import COG, make_conf, small_conf

    model = COG(make_conf({"feat_dim": 0}, small_conf))
    return estimator.save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", model, backbone="none")


def test_estimate_with_prompts_and_no_mask_png(capsys, demo, folders, tmp_path, tiny_checkpoint):
    q, r = folders["query"], folders["reference"]
    out = tmp_path / "pose.json"
    box = ",".join(map(str, _bbox(demo.query.mask)))
    from cogpose.data.segment import interior_point

    point = ",".join(map(str, interior_point(demo.reference.mask, demo.reference.depth)))
    argv = ["estimate", "--query", str(q), "--reference", str(r), "--device", "cpu", "--checkpoint",
            str(tiny_checkpoint), "--out", str(out), "--query-box", box, "--reference-point", point]
    assert main(argv) == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    assert doc["query_mask"] == f"depth segmentation of --query-box {box}"
    assert doc["reference_mask"] == f"depth segmentation of --reference-point {point}"
    assert doc["num_points"]["query"] > 0 and "ground_truth" in doc


def test_estimate_prompt_errors(capsys, demo, folders, tmp_path):
    q, r = str(folders["query"]), str(folders["reference"])
    base = ["estimate", "--query", q, "--reference", r, "--device", "cpu"]
    # a query without mask.png is searched for the object (cogpose.detect); a reference needs a mask or a prompt
    from cogpose.data.segment import interior_point

    on_query = ",".join(str(v) for v in interior_point(demo.query.mask, demo.query.depth))
    _one_error_line(capsys, base + ["--query-point", on_query], "mask.png: file not found", "--reference-box")
    mask = tmp_path / "m.png"
    demo.query.with_mask(demo.query.mask).to_folder(tmp_path / "tmpview")
    (tmp_path / "tmpview" / "mask.png").rename(mask)
    _one_error_line(capsys, base + ["--mask", str(mask), "--query-box", "1,1,50,50", "--reference-point", "320,240"],
                    "not both")
    _one_error_line(capsys, base + ["--query-box", "100,100,90,200", "--reference-point", "320,240"],
                    "--query-box 100,100,90,200", "degenerate")


# --------------------------------------------------------------------------------------------- real data
@pytest.mark.data
def test_box_prompts_on_ycbv_real(ycbv_root):
    """Every annotated YCB-Video instance from its GT box: benchmarks/bench_segment.py measures 0.81 mean IoU."""
    from cogpose.data.segment import bop_prompt_ious

    rows = bop_prompt_ious(ycbv_root, "box")
    assert len(rows) == 52
    ious = np.array([r["iou"] for r in rows])
    assert not [r for r in rows if "error" in r]
    assert ious.mean() > 0.75 and np.median(ious) > 0.8
