"""Fine-tuning the late layers of the xfeat_mnv2 backbone from cached early activations."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cogpose.errors import InputError

pytestmark = pytest.mark.usefixtures("one_thread")


def _random_backbone():
    from cogpose.features.xfeat_mnv2 import XFeatMNv2Backbone

    return XFeatMNv2Backbone(pretrained=False)


def test_late_of_early_is_extract_and_late_modules_are_the_rest():
    bb = _random_backbone()
    gen = torch.Generator().manual_seed(0)
    img = (torch.rand(2, 96, 96, 3, generator=gen) * 255).to(torch.uint8)
    uv = torch.rand(2, 40, 2, generator=gen) * 95
    with torch.no_grad():  # as the backbone's own pass: its batch norms folded (the very same function)
        acts = bb.early(img)
    assert acts["xfeat"].shape == (2, 64, 12, 12) and acts["mnv2"].shape == (2, 32, 12, 12)
    full = bb(img, uv)
    with torch.no_grad():
        torch.testing.assert_close(bb.late(acts, uv, (96, 96)), full, atol=0, rtol=0)
        # without the early taps (the cache stores only the split block's output, which is the s8 tap)
        torch.testing.assert_close(bb.late({"xfeat": acts["xfeat"], "mnv2": acts["mnv2"]}, uv, (96, 96)), full,
                                   atol=0, rtol=0)
    # with autograd (the fine-tuning's steps) the norms run unfolded: the same to float rounding
    torch.testing.assert_close(bb.late(acts, uv, (96, 96)), full, atol=1e-5, rtol=1e-4)
    late = {id(p) for m in bb.late_modules() for p in m.parameters()}
    early_names = [n for n, p in bb.named_parameters() if id(p) not in late]
    assert early_names and all(n.startswith(("xfeat.skip1", "xfeat.block1", "xfeat.block2", "xfeat.block3",
                                             "mnv2.features.0.", "mnv2.features.1.", "mnv2.features.2.",
                                             "mnv2.features.3.", "mnv2.features.4.", "mnv2.features.5.",
                                             "mnv2.features.6.")) for n in early_names)  # fmt: skip
    only_x = {id(p) for m in bb.late_modules(["xfeat"]) for p in m.parameters()}
    assert only_x < late and not any(id(p) in only_x for p in bb.mnv2.parameters())
    with pytest.raises(InputError, match="parts"):
        bb.late_modules(["dino"])
    # changing a late weight changes the output, changing nothing early keeps the activations
    with torch.no_grad():
        bb.xfeat.block_fusion[2].weight.mul_(-1.0)
    torch.testing.assert_close(bb.early(img)["xfeat"], acts["xfeat"])
    assert not torch.allclose(bb(img, uv), full)


def test_finetuned_weights_roundtrip_and_errors(tmp_path):
    from cogpose.features.xfeat_mnv2 import XFeatMNv2Backbone
    from cogpose.train.backbone_tune import save_backbone_weights

    a = _random_backbone()
    with torch.no_grad():
        for m in a.late_modules():
            for p in m.parameters():
                p.add_(0.01)
    path = tmp_path / "bb.pt"
    save_backbone_weights(a, path, {"step": 3})
    b = XFeatMNv2Backbone(pretrained=False, finetuned=path)
    img = (torch.rand(1, 64, 64, 3) * 255).to(torch.uint8)
    uv = torch.rand(1, 20, 2) * 63
    torch.testing.assert_close(b(img, uv), a(img, uv), atol=0, rtol=0)
    assert b.weight_files["finetuned"] == str(path) and not any(p.requires_grad for p in b.parameters())
    with pytest.raises(InputError, match="not found"):
        XFeatMNv2Backbone(pretrained=False, finetuned=tmp_path / "missing.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a fine-tuned"):
        XFeatMNv2Backbone(pretrained=False, finetuned=tmp_path / "other.pt")
    with pytest.raises(InputError, match="does not use"):
        XFeatMNv2Backbone(pretrained=False, use_xfeat=False, finetuned=path)



def test_checkpoints_embed_the_finetuned_weights(tmp_path):
    """An estimator checkpoint saved with ``finetuned=PATH`` carries the weights: it loads the same backbone after
    the file is gone, its info names the file it came from, and a bad file is refused at save time."""
    from tiny_model import TINY

    from cogpose.inference.checkpoint import load_model, read_checkpoint_info, save_checkpoint
    from cogpose.model import COG
    from cogpose.train.backbone_tune import save_backbone_weights

    a = _random_backbone()
    with torch.no_grad():
        for p in a.late_modules()[0].parameters():
            p.mul_(-1.0)
    path = tmp_path / "bb.pt"
    save_backbone_weights(a, path, {"step": 1})
    model = COG({**TINY, "feat_dim": a.dim})
    ckpt = save_checkpoint(tmp_path / "c.pt", model, backbone="xfeat_mnv2",
                           backbone_opts={"pretrained": False, "finetuned": str(path)})
    path.unlink()
    loaded = load_model(ckpt)
    img = (torch.rand(1, 64, 64, 3) * 255).to(torch.uint8)
    uv = torch.rand(1, 20, 2) * 63
    torch.testing.assert_close(loaded.backbone(img, uv), a(img, uv), atol=0, rtol=0)
    assert loaded.backbone.weight_files["finetuned"] == f"{path} (embedded)"
    assert read_checkpoint_info(ckpt)["backbone_opts"]["finetuned"] == {"embedded": True, "source": str(path)}
    with pytest.raises(InputError, match="not found"):
        save_checkpoint(tmp_path / "d.pt", model, backbone="xfeat_mnv2", backbone_opts={"finetuned": str(path)})

pytest.importorskip("open3d")
pytest.importorskip("pycocotools")


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    from cogpose.data.view_cache import build_view_cache
    from cogpose.features import build_backbone
    from cogpose.synth.writer import SynthConfig, generate

    out = tmp_path_factory.mktemp("bt") / "synth"
    generate(SynthConfig(out=str(out), num_images=12, views_per_object=6, views_per_scene=3, images_per_shard=6,
                         width=240, height=180, seed=4, max_distractors=1), progress=False)  # fmt: skip
    build_view_cache(out, build_backbone("xfeat_mnv2"), "xfeat_mnv2", n_store=128, image_size=96, progress=False)
    return out


def test_activation_cache_reproduces_the_view_cache_features(shards):
    from cogpose.data.view_cache import load_view_cache
    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import _late_feats, build_activation_cache, load_activation_cache

    bb = build_backbone("xfeat_mnv2")
    out = build_activation_cache(shards, shards / "cache_xfeat_mnv2", bb, progress=False)
    vc = load_view_cache(shards / "cache_xfeat_mnv2")
    acts = load_activation_cache(out, vc["name"])
    assert acts["xfeat"].shape == (len(vc["name"]), 64, 12, 12) and acts["uv"].shape == (len(vc["name"]), 128, 2)
    with torch.inference_mode():
        f = _late_feats(bb, acts, [0, 1, 2])
    # float16 activations: the features agree with the cache's to float16 precision
    torch.testing.assert_close(f, vc["feats"][:3].float(), atol=1e-2, rtol=0)
    with pytest.raises(InputError, match="not the view cache"):
        load_activation_cache(out, vc["name"][:-1])
    stamp = {f.name: f.stat().st_mtime_ns for f in out.glob("shard-*.pt")}
    build_activation_cache(shards, shards / "cache_xfeat_mnv2", bb, progress=False)  # resume: nothing rewritten
    assert {f.name: f.stat().st_mtime_ns for f in out.glob("shard-*.pt")} == stamp


def test_tuning_trains_only_the_late_layers_checkpoints_and_resumes(shards, tmp_path):
    import json

    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import BackboneTuneConfig, train_backbone

    kw = dict(train_shards=[str(shards)], val_shards=str(shards), batch_pairs=2, n_points=64, ckpt_every=2,
              val_every=2, log_every=1, val_per_bin=2, lr=1e-3, warmup=1)  # fmt: skip
    whole = train_backbone(BackboneTuneConfig(out=str(tmp_path / "a"), steps=4, **kw), progress=False)
    part = train_backbone(BackboneTuneConfig(out=str(tmp_path / "b"), steps=2, **kw), progress=False)
    rows = [json.loads(x) for x in (part / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["kind"] == "val" and rows[0]["step"] == 0  # the frozen backbone's own share first
    train_backbone(BackboneTuneConfig(out=str(part), steps=4, **kw), progress=False)  # resumes at step 2
    sa = torch.load(whole / "state.pt", weights_only=False)
    sb = torch.load(part / "state.pt", weights_only=False)
    assert sa["step"] == sb["step"] == 4
    for k in sa["late"]:
        torch.testing.assert_close(sa["late"][k], sb["late"][k])
    frozen = build_backbone("xfeat_mnv2")
    tuned = build_backbone("xfeat_mnv2", finetuned=whole / "backbone.pt")
    fs, ts = frozen.state_dict(), tuned.state_dict()
    late = {n for n, p in tuned.named_parameters() if any(p is q for m in tuned.late_modules() for q in m.parameters())}
    changed = {k for k in fs if not torch.equal(fs[k], ts[k])}
    assert changed and changed <= late | {k for k in fs if "running" in k or "num_batches" in k}
    assert not any("running" in k for k in changed)  # eval mode: BatchNorm statistics frozen


def test_novel_acts_are_the_novel_views_crops_resume_and_train_only_late_layers(shards, tmp_path):
    """``cogpose.train.novel_tune``: the recorded crops give the features the novel views' search computes (the
    query masked, the reference rendered or its own masked crop); files resume; the run resumes bit for bit."""
    import json

    import numpy as np

    from cogpose.data.view_cache import cache_shard_views, load_view_cache, view_sample
    from cogpose.features import build_backbone
    from cogpose.features.novel_view import masked_crop_features
    from cogpose.train.novel_tune import NovelTuneConfig, _late, build_novel_acts, load_novel_acts, train_novel_backbone
    from cogpose.train.novel_pairs import draw_pairs

    bb = build_backbone("xfeat_mnv2")
    vc_dir = shards / "cache_xfeat_mnv2"
    vc = load_view_cache(vc_dir)
    pairs = draw_pairs(vc, 5, (1, 1, 1, 1, 1), seed=1)
    own = build_novel_acts(vc_dir, shards, tmp_path / "own", pairs, own_share=1.0, per_file=2, backbone=bb, progress=False)
    acts = load_novel_acts(own)
    assert acts["xfeat"].shape == (5, 2, 64, 12, 12) and acts["uv"].shape == (5, 2, 128, 2)
    assert not acts["rendered"].any() and torch.equal(acts["seen"], vc["valid"][acts["r"]].bool())
    q, r = int(acts["q"][0]), int(acts["r"][0])
    views = cache_shard_views(vc, [q, r], shards)
    with torch.inference_mode():
        for role, v in ((0, q), (1, r)):  # the masked crop's features, to float16 precision
            want = masked_crop_features(bb, views[v].rgb, views[v].mask, view_sample(views[v], vc["name"][v], 128, 0)[1], 96)[0]
            torch.testing.assert_close(_late(bb, acts, [0], role, acts["uv"][[0], role])[0], want, atol=2e-2, rtol=0)
    out = build_novel_acts(vc_dir, shards, tmp_path / "rend", pairs, own_share=0.0, jitter_deg=5.0, per_file=2,
                           backbone=bb, progress=False)  # fmt: skip
    rend = load_novel_acts(out)
    assert rend["rendered"].any() and torch.equal(rend["xfeat"][:, 0], acts["xfeat"][:, 0])  # the same query crops
    k = int(torch.nonzero(rend["rendered"])[0])
    assert not torch.equal(rend["xfeat"][k, 1], acts["xfeat"][k, 1])  # the reference rendered anew
    assert (rend["seen"] <= vc["valid"][rend["r"]].bool()).all()
    first = torch.load(out / "shard-000001.pt", weights_only=False)
    (out / "shard-000001.pt").unlink()
    build_novel_acts(vc_dir, shards, out, pairs, own_share=0.0, jitter_deg=5.0, per_file=2, backbone=bb, progress=False)
    assert torch.equal(torch.load(out / "shard-000001.pt", weights_only=False)["xfeat"], first["xfeat"])
    with pytest.raises(InputError, match="other parameters"):
        build_novel_acts(vc_dir, shards, out, pairs, own_share=0.5, per_file=2, backbone=bb, progress=False)
    with pytest.raises(InputError, match="no shard"):
        load_novel_acts(tmp_path / "empty")
    kw = dict(train_shards=[str(shards)], val_shards=str(shards), pairs=6, per_file=3, pairs_dir=str(tmp_path / "tr"),
              val_dir=str(tmp_path / "va"), batch_pairs=2, n_points=64, ckpt_every=2, val_every=2, log_every=1,
              val_per_bin=1, lr=1e-3, warmup=1)  # fmt: skip
    whole = train_novel_backbone(NovelTuneConfig(out=str(tmp_path / "a"), steps=4, **kw), progress=False)
    part = train_novel_backbone(NovelTuneConfig(out=str(tmp_path / "b"), steps=2, **kw), progress=False)
    train_novel_backbone(NovelTuneConfig(out=str(part), steps=4, **kw), progress=False)  # resumes at step 2
    sa, sb = (torch.load(p / "state.pt", weights_only=False) for p in (whole, part))
    assert sa["step"] == sb["step"] == 4
    for name in sa["late"]:
        torch.testing.assert_close(sa["late"][name], sb["late"][name])
    tuned = build_backbone("xfeat_mnv2", finetuned=whole / "backbone.pt")
    fs, ts = bb.state_dict(), tuned.state_dict()
    late = {n for n, p in tuned.named_parameters() if any(p is x for m in tuned.late_modules() for x in m.parameters())}
    changed = {k for k in fs if not torch.equal(fs[k], ts[k])}
    assert changed and changed <= late
    assert np.isfinite(json.loads((whole / "metrics.jsonl").read_text().splitlines()[0])["wide"])
