"""benchmarks/calibrate_ambiguity.py: the bit-set search over the flag's tests finds what a brute-force search over
the whole grid with :func:`cogpose.inference.ambiguity.assess` finds."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "calibrate_ambiguity.py"


def _module():
    spec = importlib.util.spec_from_file_location("calibrate_ambiguity", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _records(n: int, seed: int) -> list[dict]:
    """Random records: low-overlap ones with weaker evidence than the solved ones, some evidence missing."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        low = i % 3 == 0
        ev = {"shared": float(rng.uniform(0.2, 1.0) if low else rng.uniform(0.45, 1.0)), "colour_agreement": float(rng.normal(0.1 if low else 0.3, 0.15)),
              "chroma_agreement": float(rng.normal(0.05 if low else 0.3, 0.1)),
              "chroma_spread": float(rng.uniform(0.0, 0.12)), "runner_up": float(rng.uniform(0.2, 1.1)),
              "consensus_pose": float(rng.uniform(0.0, 0.1 if low else 0.3)), "rotation_deg": float(rng.uniform(0, 180))}
        if i % 7 == 0:
            ev["chroma_agreement"] = ev["chroma_spread"] = None  # no hues: the colours settle a runner-up
        if i % 11 == 0:
            ev["consensus_pose"] = None
        out.append({"id": f"r{i}", "gt_overlap": 0.05 if low else 0.8, "rot_err_deg": 90.0 if low else 2.0,
                    "ambiguity": ev})
    return out


def test_search_matches_brute_force(monkeypatch):
    mod = _module()
    small = {k: v[:2] if k not in ("amb_min_chroma", "amb_chroma_spread") else v[:3] for k, v in mod.GRID.items()}
    small["amb_max_runner_up"] = (0.7, 9.0)
    monkeypatch.setattr(mod, "GRID", small)
    recs = _records(90, 0)
    low = [r for r in recs if r["gt_overlap"] < 0.1]
    solved = [r for r in recs if r["rot_err_deg"] < 10]
    for max_false in (0.1, 0.3):
        best = None
        for values in itertools.product(*small.values()):
            th = dict(zip(small, values))
            fl = sum(mod.flag(r, th) for r in low)
            fs = sum(mod.flag(r, th) for r in solved)
            if fs <= max_false * len(solved) and (best is None or (fl, -fs) > best):
                best = (fl, -fs)
        got = mod.search(mod._arrays(low), mod._arrays(solved), max_false)
        assert got is not None and best is not None
        th, fl, fs = got
        assert (round(fl * len(low)), -round(fs * len(solved))) == best  # the same optimum
        assert fs <= max_false + 1e-9
        # and the thresholds it returns flag what assess flags with them
        assert np.array_equal(mod.flags_fast(mod._arrays(low), th), np.array([mod.flag(r, th) for r in low]))
    # a required record no thresholds flag: no result
    never = mod._arrays([{"id": "x", "ambiguity": {"shared": 1.0, "colour_agreement": 1.0, "chroma_agreement": 1.0,
                                                    "chroma_spread": 0.2, "runner_up": 0.1, "consensus_pose": 1.0,
                                                    "rotation_deg": 170.0}}])  # fmt: skip
    assert mod.search(mod._arrays(low), mod._arrays(solved), 0.2, never) is None
