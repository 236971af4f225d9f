"""`cogpose eval` runner: oracle methods injected through the registry on ../shared/data/ycbv_real.

The oracles below are imported by name (``test_eval_runner:Oracle``) by :func:`cogpose.methods.get_method`, and by
the subprocess of the kill-and-resume test (``PYTHONPATH`` = this folder).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from cogpose import methods
from cogpose.cli import main as cli_main
from cogpose.data.pairs import OVERLAP_FACTOR, OVERLAP_MIN_MM, overlap_ratio, read_pairs
from cogpose.eval import runner
from cogpose.eval.overlap import gt_overlap_masks, overlap_iou, overlap_threshold_mm, roc_auc
from cogpose.eval.results_io import read_results

HERE = Path(__file__).resolve().parent


# ------------------------------------------------------------------------------------------------ oracles
@dataclass
class OracleResult:
    """Same attributes as cogpose.estimator.PoseResult (the runner is duck-typed)."""

    R: np.ndarray
    t: np.ndarray
    score: float
    conf_query: np.ndarray
    conf_reference: np.ndarray
    points_query: np.ndarray
    points_reference: np.ndarray
    timings: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def brute_force_overlap(pq: np.ndarray, pr: np.ndarray, T: np.ndarray, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Independent GT overlap (dense distances, no KD-tree)."""
    pr_q = pr @ T[:3, :3].T + T[:3, 3]
    d = np.linalg.norm(pq[:, None, :] - pr_q[None, :, :], axis=-1)
    return d.min(1) <= thr, d.min(0) <= thr


class Oracle:
    """Returns the GT relative pose, optionally rotated by ``noise_deg`` about a per-pair axis; confidences equal
    the GT overlap (so the overlap IoU is 1 for ``conf_noise=False``)."""

    predicts_confidence = True

    diameter_mm: float | None = None  # None: the query cloud's extent (ExactOverlapOracle: the model diameter)

    def __init__(self, noise_deg: float = 0.0, fail_key: str | None = None, sleep: float = 0.0, n_points: int = 300,
                 refine_iters: int | None = None) -> None:
        self.name = "oracle"
        self.noise_deg, self.fail_key, self.sleep, self.n_points = noise_deg, fail_key, sleep, n_points
        self.refine_iters = refine_iters
        self.log = os.environ.get("COGPOSE_TEST_ORACLE_LOG")

    def estimate(self, query, reference) -> OracleResult:
        key = f"{query.scene_id}/{query.im_id}/{query.gt_id}"
        if self.fail_key == key:
            raise RuntimeError(f"oracle refuses {key}")
        if self.sleep:
            time.sleep(self.sleep)
        T = query.pose @ np.linalg.inv(reference.pose)
        rng = np.random.default_rng([query.scene_id, query.im_id, query.gt_id])
        if self.noise_deg:
            T[:3, :3] = _rot(rng.normal(size=3), self.noise_deg) @ T[:3, :3]
        pq, _ = query.points()
        pr, _ = reference.points()
        pq = pq[rng.choice(len(pq), min(self.n_points, len(pq)), replace=False)].astype(np.float64)
        pr = pr[rng.choice(len(pr), min(self.n_points, len(pr)), replace=False)].astype(np.float64)
        T_gt = query.pose @ np.linalg.inv(reference.pose)
        diam = float(np.linalg.norm(pq.max(0) - pq.min(0))) if self.diameter_mm is None else self.diameter_mm
        gq, gr = brute_force_overlap(pq, pr, T_gt, max(OVERLAP_FACTOR * diam, OVERLAP_MIN_MM))
        if self.log:
            with open(self.log, "a", encoding="utf-8") as f:
                f.write(key + "\n")
        return OracleResult(T[:3, :3], T[:3, 3], 0.8, gq.astype(float), gr.astype(float), pq, pr,
                            {"total": self.sleep}, {"ent": [30.0, 12.0], "delta_marginal": 0.25})


class ExactOverlapOracle(Oracle):
    """Oracle whose confidences are the GT overlap with the dataset's diameter (overlap IoU exactly 1)."""

    def estimate(self, query, reference) -> OracleResult:
        import cogpose.data.bop as bop

        ds = bop.BopDataset(Path(os.environ["COGPOSE_TEST_DATASET"]))
        self.diameter_mm = ds.diameter(query.obj_id)
        return super().estimate(query, reference)


class BatchOracle(Oracle):
    """An :class:`Oracle` with ``estimate_batch`` (one call per batch, logged); a pair it refuses fails the batch."""

    def estimate_batch(self, pairs, batch_size=8):
        if self.log:
            with open(self.log + ".batches", "a", encoding="utf-8") as f:
                f.write(f"{len(pairs)}\n")
        return [self.estimate(q, r) for q, r in pairs]


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="session")
def ycbv_pairs(ycbv_root, tmp_path_factory) -> Path:
    """The default-protocol pairs of ycbv_real, made once."""
    from cogpose.data.bop import BopDataset
    from cogpose.data.pairs import make_pairs, write_pairs

    path = tmp_path_factory.mktemp("pairs") / "ycbv_pairs.json"
    write_pairs(path, make_pairs(BopDataset(ycbv_root)))
    return path


@pytest.fixture
def oracles(monkeypatch):
    monkeypatch.setitem(methods.REGISTRY, "oracle", "test_eval_runner:Oracle")
    monkeypatch.setitem(methods.REGISTRY, "oracle_exact", "test_eval_runner:ExactOverlapOracle")
    monkeypatch.setitem(methods.REGISTRY, "oracle_batch", "test_eval_runner:BatchOracle")


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


# ------------------------------------------------------------------------------------------------ unit tests
def test_overlap_masks_agree_with_pairs_ratio():
    rng = np.random.default_rng(0)
    pq = rng.uniform(0, 100, size=(400, 3))
    pr = pq[:250] + rng.normal(scale=0.5, size=(250, 3))  # reference sees the first 250 query points
    R, t = _rot([1, 2, 3], 40.0), np.array([10.0, -5.0, 300.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    pr_cam = (pr - t) @ R  # into the reference camera: x_r = R^T (x_q - t)
    thr = overlap_threshold_mm(60.0)
    assert thr == 5.0 and overlap_threshold_mm(400.0) == pytest.approx(20.0)
    gq, gr = gt_overlap_masks(pq, pr_cam, T, thr)
    bq, br = brute_force_overlap(pq, pr_cam, T, thr)
    assert np.array_equal(gq, bq) and np.array_equal(gr, br)
    assert gq.mean() == pytest.approx(overlap_ratio(pq, pr_cam @ R.T + t, thr))
    assert gq[:250].all() and gr.all()
    # perfect prediction -> 1; predicting everything -> |gt| / |all|; nothing predicted -> 0
    ov = overlap_iou(gq.astype(float), gr.astype(float), pq, pr_cam, T, thr)
    assert ov.iou == 1.0
    ov_all = overlap_iou(np.ones(400), np.ones(250), pq, pr_cam, T, thr)
    assert ov_all.iou == pytest.approx((gq.sum() + gr.sum()) / 650)
    assert overlap_iou(np.zeros(400), np.zeros(250), pq, pr_cam, T, thr).iou == 0.0


def test_select_pairs_never_splits_a_target(ycbv_pairs):
    ps = read_pairs(ycbv_pairs)
    for limit in (1, 3, 7, 20):
        sel = runner.select_pairs(ps.pairs, limit)
        assert len(sel) >= limit
        keys = {(p.query.scene_id, p.query.im_id, p.query.obj_id) for p in sel}
        for p in ps.pairs:
            if (p.query.scene_id, p.query.im_id, p.query.obj_id) in keys:
                assert any(p.query.key == s.query.key for s in sel)
    assert len(runner.select_pairs(ps.pairs, None)) == len(ps)


# ------------------------------------------------------------------------------------------------ end to end
@pytest.mark.data
def test_eval_cli_oracle_perfect(ycbv_root, ycbv_pairs, tmp_path, oracles, monkeypatch, capsys):
    monkeypatch.setenv("COGPOSE_TEST_DATASET", str(ycbv_root))
    out = tmp_path / "run"
    rc = cli_main(["eval", "--dataset", str(ycbv_root), "--method", "oracle_exact", "--pairs", str(ycbv_pairs),
                   "--limit", "5", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "AR_VSD: 1.0000" in printed and "AR: 1.0000" in printed
    scores = json.loads((out / "scores.json").read_text())
    assert scores["metrics"] == ["vsd", "mssd", "mspd"]  # ycbv_real has depth for every image
    for k in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR"):
        assert scores[k] == pytest.approx(1.0)
    assert scores["n_failed"] == 0 and scores["n_pairs"] >= 5
    assert scores["overlap_iou"] == pytest.approx(1.0)
    assert scores["ent"] == pytest.approx(12.0)  # the last stage of the per-stage list
    assert scores["delta_marginal"] == pytest.approx(0.25)
    assert scores["time_per_pair"] > 0
    csv = out / "oracle-exact_ycbv-test.csv"
    ests = read_results(csv)
    assert len(ests) == scores["n_pairs"]
    assert csv.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    # rows: the query's GT model->camera pose (oracle), one time per image
    sel = runner.select_pairs(read_pairs(ycbv_pairs).pairs, 5)
    from cogpose.data.bop import BopDataset

    ds = BopDataset(ycbv_root)
    for e, p in zip(sorted(ests, key=lambda e: (e.scene_id, e.im_id, e.obj_id)), sel):
        T = ds.pose(p.query.scene_id, p.query.im_id, p.query.gt_id)
        assert np.allclose(e.R, T[:3, :3], atol=1e-5) and np.allclose(e.t, T[:3, 3], atol=1e-3)
    rows = _jsonl(out / "pairs_results.jsonl")
    assert len(rows) == scores["n_pairs"]
    by_key = {runner.pair_key(p.query): p for p in sel}
    for r in rows:
        assert r["status"] == "ok" and r["rot_err_deg"] < 1e-3 and r["trans_err_mm"] < 1e-2 and r["ar"] == 1.0
        assert r["gt_rotation_deg"] == pytest.approx(by_key[r["key"]].rotation_deg, abs=1e-3)
        assert r["overlap"] == pytest.approx(by_key[r["key"]].overlap, abs=1e-3)
        assert (out / r["points_file"]).is_file()
    md = (out / "per_object.md").read_text()
    for o in {p.query.obj_id for p in sel}:
        assert f"| {o}" in md
    assert "**all**" in md and not (out / "failures.jsonl").exists()


@pytest.mark.data
def test_eval_noisy_oracle_and_failures(ycbv_root, ycbv_pairs, tmp_path, oracles):
    sel = runner.select_pairs(read_pairs(ycbv_pairs).pairs, 6)
    bad = runner.pair_key(sel[2].query)
    res = runner.evaluate(ycbv_root, "oracle", tmp_path / "noisy", pairs=ycbv_pairs, limit=6, progress=False,
                          method_options={"noise_deg": 25.0, "fail_key": bad}, metrics=["mssd", "mspd"])
    s = res.scores
    assert s["n_failed"] == 1 and s["n_pairs"] == len(sel)
    assert s["metrics"] == ["mssd", "mspd"] and s["AR"] is None and s.get("AR_VSD") is None
    assert s["AR_MSSD"] < 0.9  # 25 deg off and one target missed
    fails = _jsonl(tmp_path / "noisy" / "failures.jsonl")
    assert [f["key"] for f in fails] == [bad] and "oracle refuses" in fails[0]["error"]
    rows = {r["key"]: r for r in _jsonl(tmp_path / "noisy" / "pairs_results.jsonl")}
    assert rows[bad]["status"] == "failed" and rows[bad]["ar"] == 0.0
    for k, r in rows.items():
        if k != bad:
            assert r["rot_err_deg"] == pytest.approx(25.0, abs=1e-3)
    assert len(read_results(res.csv_path)) == len(sel) - 1


@pytest.mark.data
def test_eval_resume_does_not_redo_and_checks_method(ycbv_root, ycbv_pairs, tmp_path, oracles, monkeypatch):
    log = tmp_path / "calls.txt"
    monkeypatch.setenv("COGPOSE_TEST_ORACLE_LOG", str(log))
    out = tmp_path / "r"
    r1 = runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=3, progress=False, metrics=["mssd"])
    first = log.read_text().split()
    assert r1.n_estimated_now == len(first) == r1.n_pairs
    r2 = runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=8, progress=False, metrics=["mssd"])
    calls = log.read_text().split()
    assert len(calls) == len(set(calls)) == r2.n_pairs  # nothing estimated twice
    assert r2.n_estimated_now == r2.n_pairs - r1.n_pairs
    assert len(read_results(r2.csv_path)) == r2.n_pairs and r2.scores["AR_MSSD"] == pytest.approx(1.0)
    r3 = runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=8, progress=False, metrics=["mssd"])
    assert r3.n_estimated_now == 0 and len(log.read_text().split()) == len(calls)
    # a kill mid-write tears the journal's last line: the resume re-estimates that pair and every line parses
    journal = out / runner.JOURNAL
    text = journal.read_text()
    journal.write_text(text[: text.rstrip("\n").rfind("\n") + 1] + text.rstrip("\n").rsplit("\n", 1)[1][:20])
    r4 = runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=8, progress=False, metrics=["mssd"])
    assert r4.n_estimated_now == 1 and r4.scores["AR_MSSD"] == pytest.approx(1.0)
    assert len([json.loads(line) for line in journal.read_text().splitlines()]) == r2.n_pairs
    from cogpose.errors import InputError

    with pytest.raises(InputError, match="method"):
        runner.evaluate(ycbv_root, "oracle_exact", out, pairs=ycbv_pairs, limit=8, progress=False)
    # other pairs in the same folder: refused, and the folder's pairs.json is left as it was
    from cogpose.data.pairs import PairSet, write_pairs

    ps = read_pairs(ycbv_pairs)
    other = write_pairs(tmp_path / "other_pairs.json", PairSet(ps.pairs[1:], ps.dataset, ps.split, ps.params))
    before = (out / "pairs.json").read_text()
    with pytest.raises(InputError, match="pairs_fingerprint"):
        runner.evaluate(ycbv_root, "oracle", out, pairs=other, limit=8, progress=False)
    assert (out / "pairs.json").read_text() == before


@pytest.mark.data
def test_eval_batched_calls_and_a_failing_pair(ycbv_root, ycbv_pairs, tmp_path, oracles, monkeypatch):
    """--batch-size: estimate_batch per chunk of pairs; a chunk with a refused pair is rerun pair by pair, so that
    only that pair is recorded as failed; the records equal the unbatched run's."""
    log = tmp_path / "calls.txt"
    monkeypatch.setenv("COGPOSE_TEST_ORACLE_LOG", str(log))
    sel = runner.select_pairs(read_pairs(ycbv_pairs).pairs, 7)
    bad = runner.pair_key(sel[4].query)
    opts = {"fail_key": bad}
    one = runner.evaluate(ycbv_root, "oracle_batch", tmp_path / "one", pairs=ycbv_pairs, limit=7, progress=False,
                          method_options=opts, metrics=["mssd"])  # fmt: skip
    assert not (tmp_path / "calls.txt.batches").exists()  # batch 1: estimate pair by pair
    bat = runner.evaluate(ycbv_root, "oracle_batch", tmp_path / "bat", pairs=ycbv_pairs, limit=7, progress=False,
                          method_options=opts, metrics=["mssd"], batch_size=3)  # fmt: skip
    n = len(sel)
    sizes = [int(x) for x in (tmp_path / "calls.txt.batches").read_text().split()]
    assert sizes == [k for k in (min(3, n - s) for s in range(0, n, 3)) if k > 1]  # a chunk of one: estimate
    a = {r["key"]: r for r in _jsonl(tmp_path / "one" / "journal.jsonl")}
    b = {r["key"]: r for r in _jsonl(tmp_path / "bat" / "journal.jsonl")}
    assert a.keys() == b.keys() and [k for k in b if b[k]["status"] == "failed"] == [bad]
    for k in a:
        if k != bad:
            assert np.allclose(a[k]["R"], b[k]["R"]) and np.allclose(a[k]["t"], b[k]["t"])
    assert bat.scores["AR_MSSD"] == pytest.approx(one.scores["AR_MSSD"])
    from cogpose.errors import InputError

    with pytest.raises(InputError, match="batch_size"):
        runner.evaluate(ycbv_root, "oracle_batch", tmp_path / "x", pairs=ycbv_pairs, limit=2, batch_size=0)


@pytest.mark.data
def test_a_second_eval_into_one_folder_refuses(ycbv_root, ycbv_pairs, tmp_path, oracles, capsys):
    """Two runs into one --out: the second refuses with one line naming the first; a lock left by a killed run
    (its process gone) is taken over; the lock is gone after a run."""
    from cogpose.errors import InputError
    from cogpose.io import FolderLock

    out = tmp_path / "shared"
    with FolderLock(out, "cogpose eval"):  # this process is the first run, still writing
        with pytest.raises(InputError, match=r"cogpose eval \(pid \d+ on .*\) is writing there"):
            runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=2, progress=False, metrics=["mssd"])
        rc = cli_main(["eval", "--dataset", str(ycbv_root), "--method", "oracle", "--pairs", str(ycbv_pairs),
                       "--limit", "2", "--out", str(out), "--no-progress"])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert rc != 0 and len(err) == 1 and "is writing there" in err[0]
        assert not (out / "journal.jsonl").exists()
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = {"pid": int(gone.stdout), "host": socket.gethostname(), "what": "cogpose eval"}
    (out / FolderLock.NAME).write_text(json.dumps(stale))
    res = runner.evaluate(ycbv_root, "oracle", out, pairs=ycbv_pairs, limit=2, progress=False, metrics=["mssd"])
    assert res.n_estimated_now == res.n_pairs and not (out / FolderLock.NAME).exists()


@pytest.mark.data
def test_eval_with_detection_masks(ycbv_root, ycbv_pairs, tmp_path, oracles):
    """--masks FILE: detections (here: the GT visible masks, RLE-encoded, with a detection time) are used."""
    from cogpose.data.bop import BopDataset
    from cogpose.data.detections import Detection, encode_mask, save_detections

    ds = BopDataset(ycbv_root)
    sel = runner.select_pairs(read_pairs(ycbv_pairs).pairs, 3)
    dets = []
    for p in sel:
        q = p.query
        m = ds.load_mask(q.scene_id, q.im_id, q.gt_id)
        ys, xs = np.nonzero(m)
        dets.append(Detection(q.scene_id, q.im_id, q.obj_id, 0.9, np.array([xs.min(), ys.min(), np.ptp(xs), np.ptp(ys)]),
                              encode_mask(m), time=0.5))  # fmt: skip
    det_file = save_detections(tmp_path / "dets.json", dets)
    res = runner.evaluate(ycbv_root, "oracle", tmp_path / "d", pairs=ycbv_pairs, masks=det_file, limit=3,
                          progress=False, metrics=["mssd", "mspd"])  # fmt: skip
    assert res.scores["AR_MSSD"] == pytest.approx(1.0) and res.scores["n_failed"] == 0
    rows = _jsonl(tmp_path / "d" / "pairs_results.jsonl")
    assert all(r["detection_score"] == 0.9 for r in rows)
    ests = read_results(res.csv_path)
    assert all(e.time >= 0.5 for e in ests)  # the image's detection time is included


@pytest.mark.data
@pytest.mark.slow
def test_eval_kill_and_resume(ycbv_root, ycbv_pairs, tmp_path):
    """SIGKILL a `cogpose eval` subprocess after some pairs are journaled; the rerun finishes the rest only."""
    out = tmp_path / "killed"
    script = (
        "import sys\nfrom cogpose import methods\nfrom cogpose.cli import main\n"
        "methods.REGISTRY['oracle'] = 'test_eval_runner:Oracle'\nsys.exit(main(sys.argv[1:]))\n"
    )
    args = [sys.executable, "-c", script, "eval", "--dataset", str(ycbv_root), "--method", "oracle", "--pairs",
            str(ycbv_pairs), "--limit", "8", "--out", str(out), "--metrics", "mssd,mspd", "--option", "sleep=0.4",
            "--no-progress"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["COGPOSE_TEST_ORACLE_LOG"] = str(tmp_path / "calls1.txt")
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    journal = out / "journal.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.is_file() and len(journal.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"eval ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {r["key"] for r in runner.read_jsonl(journal)}
    assert 3 <= len(done_before) < 8
    env["COGPOSE_TEST_ORACLE_LOG"] = str(tmp_path / "calls2.txt")
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    second = (tmp_path / "calls2.txt").read_text().split()
    assert not done_before & set(second), "a journaled pair was estimated again"
    assert len(second) == len(set(second))
    sel = runner.select_pairs(read_pairs(ycbv_pairs).pairs, 8)
    assert done_before | set(second) == {runner.pair_key(p.query) for p in sel}
    ests = read_results(out / "oracle_ycbv-test.csv")
    assert len(ests) == len(sel)
    assert len({(e.scene_id, e.im_id, e.obj_id) for e in ests}) == len({(p.query.scene_id, p.query.im_id, p.query.obj_id) for p in sel})
    scores = json.loads((out / "scores.json").read_text())
    assert scores["AR_MSSD"] == pytest.approx(1.0) and scores["n_failed"] == 0


@pytest.mark.data
def test_eval_with_untrained_cog_estimator(ycbv_root, ycbv_pairs, tmp_path):
    """Integration with the real PoseEstimator (random weights, geometry only): confidences, ENT and the per-pair
    point files flow through; the confidence analysis reads them. No accuracy is asserted (untrained)."""
    torch = pytest.importorskip("torch")
    from cogpose.estimator import PoseEstimator
    from cogpose.eval import analysis
    from cogpose.model import COG

    torch.manual_seed(0)
    est = PoseEstimator(COG({"feat_dim": 0}), n_fine=256, n_coarse=64)
    res = runner.evaluate(ycbv_root, est, tmp_path / "cog", pairs=ycbv_pairs, limit=2, progress=False, metrics=["mssd"])
    s = res.scores
    assert s["method"] == "cog" and s["n_failed"] == 0 and s["n_pairs"] == len(res.records) >= 2
    assert s["ent"] is not None and 1.0 <= s["ent"] <= 256.0  # ENT of a plan over 256 points
    assert 0.0 <= s["overlap_iou"] <= 1.0
    assert len(read_results(res.csv_path)) == s["n_pairs"]
    pts = analysis.load_point_files([tmp_path / "cog"])
    assert len(pts) == s["n_pairs"] and pts[0]["conf_query"].shape == (256,)
    stats = analysis.confidence_statistics(pts)
    assert sum(stats["count"]) == sum(len(p["conf_query"]) + len(p["conf_reference"]) for p in pts)


def test_roc_auc_matches_pair_counting():
    from cogpose.errors import InputError

    rng = np.random.default_rng(0)
    y = rng.random(60) < 0.4
    s = np.round(rng.random(60) + 0.5 * y, 1)  # informative, with ties
    pos, neg = s[y], s[~y]
    brute = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert abs(roc_auc(s, y) - brute) < 1e-12
    assert roc_auc(-s, y) == pytest.approx(1 - brute)
    assert roc_auc(s, np.ones(60, bool)) is None
    with pytest.raises(InputError, match="scores / labels"):
        roc_auc(s, y[:10])


def test_match_inlier_share_counts_right_matches_among_points_with_a_partner():
    from cogpose.errors import InputError
    from cogpose.eval.overlap import match_inlier_share

    rng = np.random.default_rng(1)
    pq = rng.uniform(0, 100, size=(200, 3))
    R, t = _rot([0, 1, 1], 120.0), np.array([5.0, 0.0, 400.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    # the reference camera sees the first 120 query points (x_r = R^T (x_q - t)); the rest have no partner
    pr = (pq[:120] - t) @ R
    right = np.stack([np.arange(120), np.arange(120)], 1)
    assert match_inlier_share(pq, pr, right, T, 1.0) == (1.0, 120)
    # 30 of them matched to a far point, 50 without a partner matched anywhere, 10 unmatched: 80 of 120 right
    wrong = right.copy()
    wrong[:30, 1] = (wrong[:30, 1] + 60) % 120
    m = np.concatenate([wrong[:110], np.stack([np.arange(120, 170), np.zeros(50, int)], 1)])
    share, n = match_inlier_share(pq, pr, m, T, 1.0)
    assert n == 120 and share == pytest.approx(80 / 120)
    # the identity instead of the GT: no query point finds its partner
    assert match_inlier_share(pq, pr, right, np.eye(4), 1.0)[1] < 120
    assert match_inlier_share(pq, pr[:0], np.zeros((0, 2), int), T, 1.0) == (0.0, 0)
    with pytest.raises(InputError, match="out of range"):
        match_inlier_share(pq, pr, np.array([[0, 500]]), T, 1.0)


def test_read_records_pools_files_names_a_missing_one_and_skips_a_torn_tail(tmp_path):
    from cogpose.errors import InputError

    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text('{"id": 1}\n{"id": 2}\n')
    b.write_text('{"id": 3}\n{"id": 4, "tor')  # a run killed mid-write
    assert [r["id"] for r in runner.read_records([a, b])] == [1, 2, 3]
    assert [r["id"] for r in runner.read_records(str(a))] == [1, 2]
    with pytest.raises(InputError, match=r"nope\.jsonl: no such records file \(bench_wide\.py"):
        runner.read_records([a, tmp_path / "nope.jsonl"])
