"""`cogpose bench`: oracle + noisy oracle + unavailable methods on ../shared/data/ycbv_real (small --limit)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cogpose import methods
from cogpose.cli import main as cli_main
from cogpose.errors import CheckpointError, DependencyError
from cogpose.eval.bench import OVERLAP_BINS, ROTATION_BINS, bin_rows, plot_runtime_vs_ar


def noisy_oracle(**opts):
    from test_eval_runner import Oracle

    o = Oracle(noise_deg=40.0, **opts)
    o.name = "noisy"
    return o


def missing_dependency(**opts):
    raise DependencyError("optional dependency 'teaserpp' is not installed; install it with pip install 'cogpose[x]'")


def missing_checkpoint(**opts):
    raise CheckpointError("checkpoint src/cogpose/assets/cog_default.pt not found")


@pytest.fixture
def bench_methods(monkeypatch):
    monkeypatch.setitem(methods.REGISTRY, "oracle", "test_eval_runner:Oracle")
    monkeypatch.setitem(methods.REGISTRY, "noisy", "test_bench:noisy_oracle")
    monkeypatch.setitem(methods.REGISTRY, "nodep", "test_bench:missing_dependency")
    monkeypatch.setitem(methods.REGISTRY, "nockpt", "test_bench:missing_checkpoint")


def test_bin_rows_assign_pairs_to_bins():
    recs = [{"status": "ok", "gt_rotation_deg": a, "overlap": o, "rot_err_sym_deg": e, "ar_mssd": m, "ar": m, "time": 0.1}
            for a, o, e, m in [(5, 0.9, 2.0, 1.0), (45, 0.5, 20.0, 0.5), (95, 0.1, 50.0, 0.0), (29.9, 0.65, 8.0, 0.8)]]
    recs.append({"status": "failed", "gt_rotation_deg": 70.0, "overlap": 0.2, "time": 0.0})
    rows = {r["bin"]: r for r in bin_rows("m", recs, "gt_rotation_deg", ROTATION_BINS)}
    assert [rows[b]["n_pairs"] for b in ("0-30", "30-60", "60-90", ">90")] == [2, 1, 1, 1]
    assert rows["0-30"]["AR_MSSD"] == pytest.approx(0.9) and rows["0-30"]["under_10"] == 1.0
    assert rows["60-90"]["n_failed"] == 1 and rows["60-90"]["under_30"] == 0.0  # a failure counts as 180 deg
    assert rows["30-60"]["under_10"] == 0.0 and rows["30-60"]["under_30"] == 1.0
    orows = {r["bin"]: r for r in bin_rows("m", recs, "overlap", OVERLAP_BINS)}
    assert [orows[b]["n_pairs"] for b in ("<0.3", "0.3-0.6", ">0.6")] == [2, 1, 2]
    # the flag's rate and "any of the top 3 alternatives under 10 deg" per bin
    recs[2].update(ambiguous=True, alt_rot_err_sym_deg=[50.0, 4.0, 90.0])
    orows = {r["bin"]: r for r in bin_rows("m", recs, "overlap", OVERLAP_BINS)}
    assert orows["<0.3"]["flagged"] == 0.5 and orows["<0.3"]["under_10"] == 0.0 and orows["<0.3"]["top3_under_10"] == 0.5
    assert orows[">0.6"]["flagged"] == 0.0 and orows[">0.6"]["top3_under_10"] == 1.0


def test_runtime_plot_written(tmp_path):
    rows = [{"method": "a", "time_per_pair": 0.05, "AR": 0.7}, {"method": "b", "time_per_pair": 2.0, "AR": 0.4}]
    p = plot_runtime_vs_ar(rows, tmp_path / "p.png")
    from PIL import Image

    im = np.asarray(Image.open(p).convert("L"), dtype=np.float64)
    assert im.shape[0] > 200 and im.std() > 5  # not a blank canvas


@pytest.mark.data
def test_bench_cli_oracles_and_skips(ycbv_root, tmp_path, bench_methods, monkeypatch, capsys):
    log = tmp_path / "calls.txt"
    monkeypatch.setenv("COGPOSE_TEST_ORACLE_LOG", str(log))
    out = tmp_path / "bench"
    argv = ["bench", "--dataset", str(ycbv_root), "--methods", "oracle,noisy,nodep,nockpt", "--limit", "6",
            "--metrics", "mssd,mspd", "--out", str(out), "--no-progress"]  # fmt: skip
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert "| oracle |" in printed and "| noisy |" in printed and "Skipped:" in printed
    data = json.loads((out / "bench.json").read_text())
    rows = {r["method"]: r for r in data["rows"]}
    assert set(rows) == {"oracle", "noisy"}
    assert set(data["skipped"]) == {"nodep", "nockpt"}
    assert "DependencyError" in data["skipped"]["nodep"] and "CheckpointError" in data["skipped"]["nockpt"]
    assert not [*out.glob("nodep/*.csv"), *out.glob("nockpt/*.csv")]  # a method that cannot be built writes no results file
    o, n = rows["oracle"], rows["noisy"]
    assert o["AR_MSSD"] == pytest.approx(1.0) and o["AR"] == pytest.approx(1.0)
    assert o["rot_err_median"] < 1e-3 and o["under_10"] == 1.0
    assert n["AR"] < o["AR"] and n["under_30"] < 1.0
    assert o["n_pairs"] == n["n_pairs"] >= 6  # the same pairs for both
    assert o["time_per_pair"] > 0 and n["time_per_pair"] > 0
    # both methods ran on the same pairs file, each in its own folder
    for name in ("oracle", "noisy"):
        assert (out / name / "scores.json").is_file()
        assert json.loads((out / name / "pairs.json").read_text())["pairs"] == json.loads((out / "pairs.json").read_text())["pairs"]
    # binned tables cover every pair once
    for sec in ("rotation", "overlap"):
        per = [r for r in data["binned"][sec] if r["method"] == "oracle"]
        assert sum(r["n_pairs"] for r in per) == o["n_pairs"]
    with open(out / "bench.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    sections = {r["section"] for r in csv_rows}
    assert sections == {"all", "rotation", "overlap", "skipped"}
    assert float(next(r for r in csv_rows if r["section"] == "all" and r["method"] == "oracle")["AR"]) == pytest.approx(1.0)
    md = (out / "bench.md").read_text()
    assert "By GT relative rotation" in md and "By GT overlap ratio" in md
    assert (out / "runtime_vs_ar.png").stat().st_size > 5000
    # resumable: a second bench estimates nothing again
    n_calls = len(log.read_text().split())
    assert n_calls == 2 * o["n_pairs"]
    assert cli_main(argv) == 0
    assert len(log.read_text().split()) == n_calls
