"""benchmarks/bench_inference.py runs end to end (on the CPU here; with ``--device cuda`` on a GPU): stage times,
pairs per second at each batch size, exit status 0. No time is asserted (the machine is shared)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_inference.py"


@pytest.mark.skipif(not SCRIPT.is_file(), reason="benchmarks/ is not part of an installed package")
def test_bench_inference_prints_stages_and_pairs_per_second():
    args = [sys.executable, str(SCRIPT), "--devices", "cpu", "--configs", "small", "--backbone", "none", "--repeats",
            "1", "--warmup", "0", "--threads", "1", "--batch-sizes", "1", "3", "--batch-pairs", "3"]  # fmt: skip
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = [ln for ln in res.stdout.splitlines() if ln.startswith("small ")]
    assert len(rows) == 1 and "skipped" not in rows[0], res.stdout
    assert "batch 1" in res.stdout and "batch 3" in res.stdout
    rates = [float(x) for x in re.findall(r"([0-9.]+)/s", rows[0])]
    assert len(rates) == 2 and all(x > 0 for x in rates)
    assert len(re.findall(r"[0-9.]+ms", rows[0])) == 7  # six stages and the minimum total


SOAK = SCRIPT.parent / "soak.py"


@pytest.mark.slow
@pytest.mark.skipif(not SOAK.is_file(), reason="benchmarks/ is not part of an installed package")
def test_soak_samples_memory_and_judges_growth(tmp_path):
    """benchmarks/soak.py (tiny network, a few calls): RSS samples of both phases written as JSON lines, a growth
    line per phase; a limit below zero growth fails the run (the judge can say no)."""
    import json

    out = tmp_path / "soak.jsonl"
    args = [sys.executable, str(SOAK), "--tiny", "--estimates", "12", "--track", "12", "--every", "4", "--warmup",
            "4", "--out", str(out)]  # fmt: skip
    res = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=SOAK.parent)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["calls"] for r in rows if r["phase"] == "estimate"] == [4, 8, 12]
    assert [r["calls"] for r in rows if r["phase"] == "track"] == [4, 8, 12]
    assert all(r["rss_mib"] > 0 for r in rows)
    assert "estimate: RSS growth" in res.stdout and "track: RSS growth" in res.stdout
    strict = subprocess.run(args[:-2] + ["--max-growth-mib", "-1"], capture_output=True, text=True, timeout=900,
                            cwd=SOAK.parent)  # fmt: skip
    assert strict.returncode == 1 and "limit -1 MiB" in strict.stdout
