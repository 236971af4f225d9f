"""benchmarks/bench_wide.py's method specs: ``name[@checkpoint][:key=value+...]`` with ``post.``, ``novel.``,
``matching.`` and ``backbone.`` options reach the estimator (``matching.``: the model's conf)."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_wide.py"


@pytest.mark.skipif(not SCRIPT.is_file(), reason="benchmarks/ is not part of an installed package")
def test_a_spec_sets_post_and_novel_view_options():
    build = runpy.run_path(str(SCRIPT), run_name="bench_wide")["build"]
    label, est = build("cog_untrained:pipeline=paper+post.tau=0.05+novel.refine=true+novel.prefilter=8")
    assert label.startswith("cog_untrained:")
    assert est.pipeline == "paper" and est.post.tau == pytest.approx(0.05)
    assert est.novel is not None and est.novel.refine and est.novel.prefilter == 8
    _, plain = build("cog_untrained")
    assert plain.novel is None and plain.model.conf.matching.robust_iters == 0
    _, robust = build("cog_untrained:matching.robust_iters=5+matching.robust_sigma=0.2")
    assert robust.model.conf.matching.robust_iters == 5 and robust.model.conf.matching.robust_sigma == pytest.approx(0.2)


@pytest.mark.skipif(not SCRIPT.is_file(), reason="benchmarks/ is not part of an installed package")
def test_a_spec_sets_backbone_options_and_novel_options_after_novel_views(tmp_path):
    import torch

    from cogpose.features.xfeat_mnv2 import XFeatMNv2Backbone
    from cogpose.train.backbone_tune import save_backbone_weights

    build = runpy.run_path(str(SCRIPT), run_name="bench_wide")["build"]
    bb = XFeatMNv2Backbone(pretrained=False)
    with torch.no_grad():
        for m in bb.late_modules():
            for p in m.parameters():
                p.mul_(0.5)
    save_backbone_weights(bb, tmp_path / "bb.pt", {"step": 1})
    _, est = build(f"cog_untrained:backbone.finetuned={tmp_path / 'bb.pt'}+novel_views=true+novel.prefilter=2")
    assert est.backbone.weight_files["finetuned"] == str(tmp_path / "bb.pt")
    assert est.novel is not None and est.novel.prefilter == 2


@pytest.mark.skipif(not SCRIPT.is_file(), reason="benchmarks/ is not part of an installed package")
def test_records_carry_the_novel_views_choice_and_resume(tmp_path):
    from types import SimpleNamespace

    import numpy as np

    run_method = runpy.run_path(str(SCRIPT), run_name="bench_wide")["run_method"]
    calls = []

    class Fake:
        def estimate(self, q, r):
            calls.append(1)
            nv = {"candidate": np.int64(3), "support": 40, "support_own": 12, "tilt_deg": 40.0, "refined": False,
                  "rotation": np.eye(3)}  # fmt: skip
            return SimpleNamespace(T=np.linalg.inv(r.pose) @ q.pose, score=0.5, extra={"novel_view": nv})

    pose = np.eye(4)
    pose[:3, 3] = (0, 0, 500)
    pair = {"id": "a", "bin": "0-30", "rotation_deg": 0.0, "obj_id": 1, "sym_R": [np.eye(3)],
            "query": SimpleNamespace(pose=pose), "reference": SimpleNamespace(pose=pose)}  # fmt: skip
    rec = run_method(Fake(), [pair], tmp_path / "r.jsonl", "x")[0]
    assert rec["rot_err_deg"] < 1e-6 and rec["novel_view"] == {"candidate": 3, "support": 40, "support_own": 12,
                                                               "tilt_deg": 40.0, "refined": False}  # fmt: skip
    run_method(Fake(), [pair], tmp_path / "r.jsonl", "x")  # recorded: not estimated again
    assert len(calls) == 1
