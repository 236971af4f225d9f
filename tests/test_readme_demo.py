"""The README's demo numbers are re-measured: the shipped checkpoint on the demo pair (seed 0) must give the
rotation and translation errors the README states (to the printed precision, with a small margin)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
pytestmark = pytest.mark.usefixtures("one_thread")


def stated_demo_errors() -> tuple[float, float]:
    m = re.search(r"error vs truth: rotation ([0-9.]+) deg, translation ([0-9.]+) mm", README.read_text())
    assert m, "README.md: the demo's 'error vs truth' line is missing"
    return float(m.group(1)), float(m.group(2))


def test_demo_error_is_the_one_the_readme_states():
    from cogpose.demo_scene import make_demo_pair
    from cogpose.estimator import PoseEstimator
    from cogpose.geometry.transforms import pose_errors

    rot, trans = stated_demo_errors()
    pair = make_demo_pair(0)
    result = PoseEstimator.from_pretrained(seed=0).estimate(pair.query, pair.reference)
    got_rot, got_trans = map(float, pose_errors(np.asarray(result.T, dtype=np.float64), pair.T_q_r))
    assert got_rot == pytest.approx(rot, abs=0.05) and got_trans == pytest.approx(trans, abs=0.5), (
        f"demo seed 0: rotation {got_rot:.2f} deg, translation {got_trans:.1f} mm; the README says {rot} / {trans}")
