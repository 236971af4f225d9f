"""The wide-baseline yardstick's pieces: binned pair selection, symmetry detection, symmetric errors, tables."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from cogpose.eval.wide import (
    WIDE_BINS,
    bin_label,
    bin_summary,
    cross_scene_pairs,
    detect_symmetries,
    is_degenerate,
    select_binned_pairs,
    symmetric_rotation_error,
    synth_symmetries,
)
from cogpose.geometry.transforms import rotation_error_deg


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def _view(obj, R):
    T = np.eye(4)
    T[:3, :3] = R
    return SimpleNamespace(obj_id=obj, pose=T, name=f"{obj}")


def test_binned_pairs_are_balanced_deterministic_and_in_their_bins():
    rng = np.random.default_rng(0)
    views = []
    for obj in (1, 2, 3):
        for k in range(14):  # views spread over angles about a random axis: every bin gets candidates
            views.append(_view(obj, _rot(rng.normal(size=3), k * 13.0)))
    a = select_binned_pairs(views, per_bin=6, seed=3)
    b = select_binned_pairs(views, per_bin=6, seed=3)
    assert a == b
    assert a != select_binned_pairs(views, per_bin=6, seed=4)
    for p in a:
        lo, hi = next(bb for bb in WIDE_BINS if f"{int(bb[0])}-{int(round(bb[1]))}" == p["bin"])
        ang = rotation_error_deg(views[p["query"]].pose[:3, :3], views[p["reference"]].pose[:3, :3])
        assert lo <= ang < hi and abs(ang - p["rotation_deg"]) < 1e-6
        assert views[p["query"]].obj_id == views[p["reference"]].obj_id and p["query"] != p["reference"]
    for lab in {p["bin"] for p in a}:
        objs = [views[p["query"]].obj_id for p in a if p["bin"] == lab]
        assert len(objs) <= 6
        if len(objs) == 6:  # round-robin: 2 per object when all three have enough candidates
            assert max(objs.count(o) for o in set(objs)) - min(objs.count(o) for o in set(objs)) <= 1
    excl = select_binned_pairs(views, per_bin=6, seed=3, exclude_objects=[2])
    assert all(views[p["query"]].obj_id != 2 for p in excl)


def _cylinder(r=30.0, h=120.0, n=48):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    v = np.concatenate([np.c_[ring, np.full(n, -h / 2)], np.c_[ring, np.full(n, h / 2)], [[0, 0, -h / 2], [0, 0, h / 2]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + i], [j, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.array(f)


def _box(a=100.0, b=60.0, c=30.0):
    import itertools

    v = np.array(list(itertools.product([-a / 2, a / 2], [-b / 2, b / 2], [-c / 2, c / 2])))
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
         [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


def test_detect_symmetries_of_simple_shapes():
    v, f = _cylinder()
    info = detect_symmetries(v, f)
    assert len(info["symmetries_continuous"]) == 1
    ax = np.asarray(info["symmetries_continuous"][0]["axis"])
    assert abs(abs(ax[2]) - 1) < 1e-3  # the cylinder's axis
    assert len(info["symmetries_discrete"]) >= 1 and not is_degenerate(info)  # + the flip end over end
    v, f = _box()
    info = detect_symmetries(v, f)
    assert info["symmetries_continuous"] == [] and len(info["symmetries_discrete"]) == 3  # 3 half turns
    # an asymmetric shape (box with a shifted apex) has none
    v2 = np.vstack([v, [[35.0, 12.0, 50.0]]])
    f2 = np.vstack([f, [[4, 5, 8], [5, 7, 8], [7, 6, 8], [6, 4, 8]]])
    info = detect_symmetries(v2, f2)
    assert info["symmetries_continuous"] == [] and info["symmetries_discrete"] == []
    with pytest.raises(Exception, match="mesh"):
        detect_symmetries(np.zeros((3, 2)), f)


def test_symmetric_rotation_error():
    from cogpose.data.bop_io import symmetry_arrays

    v, f = _cylinder()
    Rs = symmetry_arrays(detect_symmetries(v, f), max_sym_disc_step=0.01)[0]
    R_gt = _rot([0.3, -0.2, 0.9], 70)
    spun = R_gt @ _rot([0, 0, 1], 123.0)  # a turn about the symmetry axis: the same pose for BOP
    assert symmetric_rotation_error(spun, R_gt, Rs) < 1.0
    assert symmetric_rotation_error(spun, R_gt) == pytest.approx(123.0, abs=1e-6)
    tilted = R_gt @ _rot([1, 0, 0], 40.0)
    assert symmetric_rotation_error(tilted, R_gt, Rs) == pytest.approx(40.0, abs=1.0)


def test_bin_summary_rows():
    recs = [{"bin": "0-30", "rot_err_deg": e, "pos_err_mm": 1.0, "time_s": 0.1} for e in (1, 5, 20, 40)]
    recs += [{"bin": "120-180", "rot_err_deg": 170.0, "pos_err_mm": 9.0, "time_s": 0.3}]
    rows = {r["bin"]: r for r in bin_summary(recs)}
    assert rows["0-30"]["pairs"] == 4 and rows["0-30"]["under_10"] == 0.5 and rows["0-30"]["under_30"] == 0.75
    assert rows["0-30"]["median_rot_deg"] == pytest.approx(12.5)
    assert rows["all"]["pairs"] == 5 and "30-60" not in rows


def test_score_calibration_and_cli(tmp_path):
    import json

    from cogpose.cli import main as cli_main
    from cogpose.eval.wide import score_calibration

    rng = np.random.default_rng(0)
    score = rng.random(200)
    err = np.where(rng.random(200) < score, 2.0, 90.0)  # higher score, more often right
    recs = [{"score": float(s), "rot_err_deg": float(e)} for s, e in zip(score, err)]
    cal = score_calibration(recs, n_bins=4)
    assert sum(cal["count"]) == 200 and len(cal["under_10"]) == 4
    assert cal["under_10"][-1] > cal["under_10"][0] + 0.3
    f = tmp_path / "r.jsonl"
    f.write_text("\n".join(json.dumps(r) for r in recs))
    assert cli_main(["analyze", "confidence", "--records", str(f), "--bins", "4", "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 5000 and (tmp_path / "c.json").is_file()
    with pytest.raises(Exception, match="scores"):
        score_calibration([{"score": None, "rot_err_deg": 1.0}])


def test_synth_symmetries_of_a_generated_folder(tmp_path):
    """Every object of a ``cogpose synth`` folder gets its symmetry rotations (identity first), a name, and the
    ball-like ones are listed as degenerate; the library is rebuilt from synth_config.json alone."""
    from cogpose.cli import main as cli_main

    out = tmp_path / "syn"
    assert cli_main(["synth", "--out", str(out), "--width", "160", "--height", "120", "--no-progress",
                     "--num-images", "2", "--views-per-object", "1", "--seed", "3"]) == 0  # fmt: skip
    syms, names, degenerate = synth_symmetries([out])
    assert syms and set(syms) == set(names) and set(degenerate) <= set(syms)
    for R in syms.values():
        assert R.ndim == 3 and R.shape[1:] == (3, 3) and np.allclose(R[0], np.eye(3))
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)


def test_cross_scene_pairs_of_ycbv_real(ycbv_root):
    pairs = cross_scene_pairs(ycbv_root)
    assert len(pairs) == 8  # the yardstick's 8 real pairs (the mustard bottle seen in two videos)
    for p in pairs:
        assert p["query"].scene_id != p["reference"].scene_id
        lo, hi = next(b for b in WIDE_BINS if bin_label(b) == p["bin"])
        assert lo <= p["rotation_deg"] < hi and 0.0 <= p["overlap"] <= 1.0
        assert p["sym_R"].shape[1:] == (3, 3) and p["label"].count("<-") == 1



def test_sign_test_p_matches_the_binomial_test():
    from cogpose.errors import InputError
    from cogpose.eval.wide import sign_test_p

    scipy_stats = pytest.importorskip("scipy.stats")
    for k, n in [(0, 5), (1, 5), (5, 5), (6, 23), (17, 23), (12, 24), (3, 7), (0, 1)]:
        assert sign_test_p(k, n) == pytest.approx(scipy_stats.binomtest(k, n, 0.5).pvalue, rel=1e-9)
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(12, 24) == 1.0  # an even split is no evidence either way
    with pytest.raises(InputError, match="k <= n"):
        sign_test_p(4, 3)


def test_paired_comparison_counts_pairs_solved_by_one_method_only():
    from cogpose.eval.wide import paired_comparison, pool_records

    # A solves pairs 0-6 of bin 0-30, B pairs 2-9; pair 9 lacks a record of A (not common); pair 8 of A has no error
    a = [{"id": f"p{i}", "bin": "0-30", "rot_err_deg": 1.0 if i < 7 else 50.0} for i in range(9)]
    a[8]["rot_err_deg"] = None
    b = [{"id": f"p{i}", "bin": "0-30", "rot_err_deg": 2.0 if 2 <= i else 90.0} for i in range(10)]
    b += [{"id": "q0", "bin": "90-120", "rot_err_deg": 3.0}]
    a += [{"id": "q0", "bin": "90-120", "rot_err_deg": float("nan")}]
    rows = {r["bin"]: r for r in paired_comparison(a, b)}
    assert set(rows) == {"0-30", "90-120", "all"}
    r = rows["0-30"]
    assert (r["pairs"], r["a"], r["b"], r["only_a"], r["only_b"]) == (9, 7, 7, 2, 2)
    assert r["p"] == 1.0
    assert (rows["90-120"]["only_a"], rows["90-120"]["only_b"]) == (0, 1)
    assert rows["all"]["pairs"] == 10 and rows["all"]["only_b"] == 3
    # a stricter threshold turns B's 2-deg pairs into failures
    strict = {r["bin"]: r for r in paired_comparison(a, b, threshold_deg=1.5)}
    assert (strict["0-30"]["a"], strict["0-30"]["b"], strict["0-30"]["only_a"]) == (7, 0, 7)
    assert strict["0-30"]["p"] == pytest.approx(2 / 2**7)
    # pooling draws counts a shared pair once, keeping its first record
    pooled = pool_records(a[:5], a[3:], [{"id": "p0", "bin": "0-30", "rot_err_deg": 99.0}])
    assert len(pooled) == len(a) and pooled[0]["rot_err_deg"] == 1.0


def test_pool_records_needs_ids():
    from cogpose.errors import InputError
    from cogpose.eval.wide import pool_records

    with pytest.raises(InputError, match="without an 'id'"):
        pool_records([{"bin": "0-30", "rot_err_deg": 1.0}])


def test_compare_wide_pools_draws_and_names_a_missing_file(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "compare_wide.py"

    def write(name, recs):
        p = tmp_path / name
        p.write_text("".join(json.dumps(r) + "\n" for r in recs))
        return str(p)

    # two draws sharing pair s1; A solves s0-s2, B only s2; one ycbv record, left out by default
    a = [write("a0.jsonl", [{"id": f"s{i}", "bin": "90-120", "rot_err_deg": 1.0} for i in (0, 1)]),
         write("a1.jsonl", [{"id": f"s{i}", "bin": "90-120", "rot_err_deg": 1.0} for i in (1, 2)]
               + [{"id": "ycbv:x", "bin": "30-60", "rot_err_deg": 1.0}])]  # fmt: skip
    b = [write("b0.jsonl", [{"id": f"s{i}", "bin": "90-120", "rot_err_deg": 1.0 if i == 2 else 40.0} for i in range(3)])]
    res = subprocess.run([sys.executable, str(script), "--a", *a, "--b", *b, "--names", "cog", "untrained"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert "cog: 2 file(s), 3 distinct pairs" in res.stdout
    assert "| 90-120 | 3 | 3 | 1 | 2 | 0 | 0.500 |" in res.stdout
    assert "30-60" not in res.stdout
    ok = subprocess.run([sys.executable, str(script), "--a", *a, "--b", *b, "--expect", "3,1"], capture_output=True, text=True)
    drift = subprocess.run([sys.executable, str(script), "--a", *a, "--b", *b, "--expect", "3,2"], capture_output=True,
                           text=True)  # fmt: skip
    assert ok.returncode == 0 and drift.returncode != 0 and "solved 3,1" in drift.stderr
    bad = subprocess.run([sys.executable, str(script), "--a", str(tmp_path / "nope.jsonl"), "--b", *b],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode != 0 and "nope.jsonl: no such records file" in bad.stderr
