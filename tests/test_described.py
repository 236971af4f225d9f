"""The point-described backbone's network side: widening a trained network's feature input keeps its outputs."""

from __future__ import annotations

import pytest
import torch

from cogpose.errors import InputError
from cogpose.features.described import widen_feature_input
from cogpose.model import COG
from tiny_model import TINY


def _batch(d_f: int, gen: torch.Generator, n: int = 48, nc: int = 16) -> dict:
    b: dict = {}
    for s in ("q", "r"):
        b[f"{s}_points"] = torch.randn(1, n, 3, generator=gen) * 40 + torch.tensor([0.0, 0.0, 500.0])
        b[f"{s}_valid"] = torch.ones(1, n, dtype=torch.bool)
        b[f"{s}_feats"] = torch.randn(1, n, d_f, generator=gen)
        b[f"{s}_coarse_idx"] = torch.randperm(n, generator=gen)[:nc][None]
    return b


def test_widened_network_computes_what_the_trained_one_did():
    torch.manual_seed(0)
    old = COG({**TINY, "feat_dim": 10}).eval()
    hidden = max(TINY["semantic"]["dim"], 10 // 2)
    new = COG({**TINY, "feat_dim": 14, "semantic": {**TINY["semantic"], "hidden": hidden}}).eval()
    new.load_state_dict(widen_feature_input(old.state_dict(), 10, 14))
    gen = torch.Generator().manual_seed(1)
    b = _batch(10, gen)
    wide = {**b, **{f"{s}_feats": torch.cat([b[f"{s}_feats"], torch.randn(1, 48, 4, generator=gen)], -1) for s in "qr"}}
    with torch.no_grad():
        a, c = old(b), new(wide)
    torch.testing.assert_close(c["R"], a["R"])
    torch.testing.assert_close(c["t"], a["t"])
    # and the new columns are read once trained: a non-zero weight there changes the output
    with torch.no_grad():
        new.coarse.feat_in.weight[:, 10:] = 1.0
        assert not torch.allclose(new(wide)["coarse"]["c_p"], c["coarse"]["c_p"])
    with pytest.raises(InputError, match="d_new"):
        widen_feature_input(old.state_dict(), 10, 8)


def test_widened_checkpoint_estimates_as_the_shipped_one(tmp_path, one_thread):
    """A shipped checkpoint widened for a point-described backbone (`widen_checkpoint`) loads with that backbone
    (its options embed the descriptor's weights) and, with zero weights on the new columns, returns the shipped pose."""
    from cogpose.demo_scene import make_demo_pair
    from cogpose.estimator import PoseEstimator
    from cogpose.features.described import PointDescribedBackbone
    from cogpose.inference.checkpoint import widen_checkpoint
    from cogpose.features.point_descriptor import PointDescriptor, save_descriptor

    torch.manual_seed(0)
    weights = save_descriptor(PointDescriptor({"d_in": 0, "width": 8, "d_out": 6}), tmp_path / "desc.pt")
    out = widen_checkpoint("cog_default", weights, tmp_path / "wide.pt")
    weights.unlink()  # the checkpoint carries the descriptor's weights: it loads without the file
    from cogpose.inference.checkpoint import read_checkpoint_info

    assert read_checkpoint_info(out)["backbone_opts"]["point_descriptor"]["conf"]["d_out"] == 6
    pair = make_demo_pair(seed=0)
    base = PoseEstimator.from_pretrained("cog_default", seed=0).estimate(pair.query, pair.reference)
    est = PoseEstimator.from_pretrained(out, seed=0)
    assert isinstance(est.backbone, PointDescribedBackbone) and est.backbone.dim == 198
    res = est.estimate(pair.query, pair.reference)
    torch.testing.assert_close(torch.as_tensor(res.R), torch.as_tensor(base.R), atol=1e-5, rtol=0)
    assert abs(res.score - base.score) < 1e-5
