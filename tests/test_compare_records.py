"""scripts/compare_records.py: per-field max differences of two runs' records, non-zero exit on a difference."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_records.py"


def _main():
    spec = importlib.util.spec_from_file_location("compare_records", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _write(path: Path, records: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def test_equal_within_tolerance_and_timings_ignored(tmp_path, capsys):
    main = _main()
    a = _write(tmp_path / "a.jsonl", [{"id": "p1", "rot_err_deg": 1.0, "R": [[1, 0], [0, 1]], "time_s": 3.0},
                                      {"id": "p2", "rot_err_deg": 2.0, "status": "ok", "time_s": 1.0}])  # fmt: skip
    b = _write(tmp_path / "b.jsonl", [{"id": "p2", "rot_err_deg": 2.0 + 1e-9, "status": "ok", "time_s": 9.0},
                                      {"id": "p1", "rot_err_deg": 1.0, "R": [[1, 0], [0, 1]], "time_s": 5.0}])  # fmt: skip
    assert main([str(a), str(b)]) == 0
    assert "identical" in capsys.readouterr().out


def test_differences_are_reported_per_field(tmp_path, capsys):
    main = _main()
    a = _write(tmp_path / "a.jsonl", [{"id": "p1", "rot_err_deg": 1.0, "status": "ok", "R": [1.0, 2.0]}])
    b = _write(tmp_path / "b.jsonl", [{"id": "p1", "rot_err_deg": 1.5, "status": "ok", "R": [1.0, 2.0]}])
    assert main([str(a), str(b)]) == 1
    out = capsys.readouterr().out
    assert "rot_err_deg" in out and "0.5" in out and "DIFFERENT" in out
    c = _write(tmp_path / "c.jsonl", [{"id": "p1", "rot_err_deg": 1.0, "status": "failed", "R": [1.0, 2.0]},
                                      {"id": "p9", "rot_err_deg": 1.0}])  # fmt: skip
    assert main([str(a), str(c)]) == 1
    out = capsys.readouterr().out
    assert "status" in out and "'p9' only in the second" in out
