"""Label-free adaptation (`cogpose adapt`): unlabeled view folders -> cache -> unsupervised fine-tune -> checkpoint."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from cogpose.errors import InputError

pytest.importorskip("open3d")
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Path:
    """ROOT/<object>/<view>/: the demo's two objects, four views each (two demo pairs), no poses used."""
    from cogpose.demo_scene import make_demo_pair

    root = tmp_path_factory.mktemp("adapt") / "views"
    for obj in ("airplane", "procedural"):
        for seed in (0, 1):
            pair = make_demo_pair(seed=seed, which=obj)
            pair.query.to_folder(root / f"obj{obj}" / f"s{seed}_q")
            pair.reference.to_folder(root / f"obj{obj}" / f"s{seed}_r")
    return root


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    from tiny_model import TINY

    from cogpose.estimator import save_checkpoint
    from cogpose.model import COG

    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 192})
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    meta = {"n_fine": 128, "n_coarse": 32, "image_size": 112, "loss": {"supervised": True, "gamma_match": 1.0,
                                                                        "conf_label": "gt_overlap"}}
    return save_checkpoint(path, model, backbone="xfeat_mnv2", meta=meta)


def test_folder_cache_has_no_poses_and_pairs_carry_none(collection, tmp_path):
    from cogpose.data.view_cache import CachedPairDataset, build_folder_view_cache, load_view_cache, view_folders
    from cogpose.features import build_backbone

    assert sorted(view_folders(collection)) == ["objairplane", "objprocedural"]
    out = build_folder_view_cache(collection, build_backbone("xfeat_mnv2").eval(), "xfeat_mnv2", tmp_path / "c",
                                  n_store=128, image_size=112, progress=False)  # fmt: skip
    data = load_view_cache(out)
    assert len(data["name"]) == 8 and torch.isnan(data["pose"]).all()
    assert len(set(data["obj_id"].tolist())) == 2
    with pytest.raises(InputError, match="ignore_poses"):
        CachedPairDataset(data, n_fine=64, n_coarse=16)
    ds = CachedPairDataset(data, n_fine=64, n_coarse=16, pairs_per_epoch=12, ignore_poses=True)
    samples = list(ds)
    assert len(samples) == 12
    for s in samples:
        assert "T_q_r" not in s and not bool(s["has_gt"])
        assert s["q_points"].shape == (64, 3) and s["q_feats"].shape[0] == 64
    # pairs are views of one object (the two views of a pair come from the same object folder)
    assert sum(ds.pair_counts()) == 2 * (4 * 3 // 2)
    # max_index_gap: only views at most K apart in the capture order (sorted folder names) are paired
    near = CachedPairDataset(data, n_fine=64, n_coarse=16, pairs_per_epoch=12, ignore_poses=True, max_index_gap=1)
    assert sum(near.pair_counts()) == 2 * 3
    names = list(data["name"])
    for pairs in near.by_obj_bin.values():
        for a, b in pairs[0]:
            na, nb = names[a].split("/"), names[b].split("/")
            assert na[0] == nb[0]
            order = sorted(n.split("/")[1] for n in names if n.startswith(na[0] + "/"))
            assert abs(order.index(na[1]) - order.index(nb[1])) == 1
    with pytest.raises(InputError, match="max_index_gap"):
        CachedPairDataset(data, n_fine=64, n_coarse=16, ignore_poses=True, max_index_gap=-1)


def test_view_folders_errors(tmp_path):
    from cogpose.data.view_cache import view_folders

    with pytest.raises(InputError, match="not found"):
        view_folders(tmp_path / "nope")
    (tmp_path / "a" / "v0").mkdir(parents=True)
    with pytest.raises(InputError, match="two or more view folders"):
        view_folders(tmp_path)


def test_unsupervised_loss_reads_no_pose():
    """With the adaptation loss conf the total loss is the same with or without the GT pose in the batch."""
    from tiny_model import TINY

    from cogpose.losses import compute_losses
    from cogpose.model import COG
    from cogpose.train.adapt import UNSUPERVISED_LOSS

    torch.manual_seed(0)
    model = COG(TINY)
    B, N = 2, 64
    P = torch.randn(B, N, 3)
    batch = {"q_points": P, "r_points": P + 0.05 * torch.randn(B, N, 3), "q_valid": torch.ones(B, N, dtype=torch.bool),
             "r_valid": torch.ones(B, N, dtype=torch.bool), "q_coarse_idx": torch.arange(16).expand(B, 16),
             "r_coarse_idx": torch.arange(16).expand(B, 16)}  # fmt: skip
    out = model(batch)
    loss_free, _ = compute_losses(out, batch, {**UNSUPERVISED_LOSS, "gamma_match": 0.0})
    gt = dict(batch, T_q_r=torch.eye(4).expand(B, 4, 4).clone(), has_gt=torch.ones(B, dtype=torch.bool))
    loss_gt, _ = compute_losses(out, gt, UNSUPERVISED_LOSS)
    assert torch.allclose(loss_free, loss_gt)
    loss_sup, _ = compute_losses(out, gt, {"supervised": True, "gamma_match": 1.0})
    assert not torch.allclose(loss_free, loss_sup)  # the check above could fail: GT does change a supervised loss


def test_adapt_runs_resumes_and_exports(collection, tiny_ckpt, tmp_path):
    from cogpose.estimator import PoseEstimator, load_checkpoint
    from cogpose.features import build_backbone
    from cogpose.train.adapt import adapt, adapt_config, prepare_sources

    run = tmp_path / "run"
    caches = prepare_sources([collection], run, lambda: build_backbone("xfeat_mnv2").eval(), "xfeat_mnv2",
                             n_store=256, image_size=112, progress=False)  # fmt: skip
    assert caches == [run / "cache" / "0_views"] and (caches[0] / "shard-000001.pt").is_file()
    # a second call reuses the cache (no backbone needed)
    assert prepare_sources([collection], run, None, "xfeat_mnv2", n_store=256, image_size=112, progress=False) == caches
    cfg = adapt_config(tiny_ckpt, caches, run, steps=2, batch_size=2, overrides=["train.progress=false", "train.threads=1"])
    assert cfg["loss"]["supervised"] is False and cfg["loss"]["conf_label"] == "pseudo"
    assert cfg["loss"]["gamma_match"] == 0.0 and cfg["data"]["cache"]["ignore_poses"] is True
    assert cfg["data"]["reader"]["n_fine"] == 128
    summary = adapt(cfg)
    assert summary["step"] == 2 and not summary["interrupted"]
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == 2 and all(r["rot_err_deg"] in ("nan", "") for r in rows)  # no GT anywhere in training
    before, after = load_checkpoint(tiny_ckpt)["model"], load_checkpoint(run / "adapted.pt")["model"]
    assert any(not torch.equal(before[k], after[k]) for k in before)
    est = PoseEstimator.from_pretrained(run / "adapted.pt", device="cpu")
    assert est is not None
    # resume to more steps continues the same run
    cfg2 = adapt_config(tiny_ckpt, caches, run, steps=3, batch_size=2, overrides=["train.progress=false", "train.threads=1"])
    assert adapt(cfg2, resume=True)["step"] == 3
    assert len(list(csv.DictReader(open(run / "metrics.csv")))) == 3


def test_adapt_pseudo_pose_mode(collection, tiny_ckpt, tmp_path):
    from cogpose.features import build_backbone
    from cogpose.train.adapt import PSEUDO_POSE_LOSS, adapt, adapt_config, prepare_sources

    run = tmp_path / "run"
    caches = prepare_sources([collection], run, lambda: build_backbone("xfeat_mnv2").eval(), "xfeat_mnv2",
                             n_store=256, image_size=112, progress=False)  # fmt: skip
    cfg = adapt_config(tiny_ckpt, caches, run, steps=1, batch_size=2, pseudo_pose=True,
                       overrides=["train.progress=false", "train.threads=1", "train.pseudo_pose.min_score=0.0",
                                  "train.pseudo_pose.geo_hypotheses=16"])  # FPFH hypotheses in the pseudo poses too
    assert all(cfg["loss"][k] == v for k, v in PSEUDO_POSE_LOSS.items()) and cfg["train"]["pseudo_pose"]["enabled"]
    assert cfg["train"]["pseudo_pose"]["geo_hypotheses"] == 16
    assert adapt(cfg)["step"] == 1
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert float(rows[0]["pseudo_accept"]) == 1.0 and rows[0]["rot_err_deg"] in ("nan", "")
    with pytest.raises(InputError, match="label-free"):  # the paper's unsupervised pose loss with pseudo poses on
        adapt_config(tiny_ckpt, caches, run, pseudo_pose=True, overrides=["loss.supervised=false"])


def test_adapt_refuses_losses_that_need_gt(tiny_ckpt, tmp_path):
    from cogpose.train.adapt import adapt_config

    for bad in ("loss.supervised=true", "loss.gamma_match=1.0", "loss.conf_label=gt_overlap",
                "data.cache.ignore_poses=false"):  # fmt: skip
        with pytest.raises(InputError, match="label-free"):
            adapt_config(tiny_ckpt, [tmp_path], tmp_path / "r", overrides=[bad])


def test_adapt_cli_errors(tmp_path, capsys):
    from cogpose.cli import main

    assert main(["adapt", "--data", str(tmp_path / "none"), "--run-dir", str(tmp_path / "r")]) != 0
    assert "--data" in capsys.readouterr().err


def test_label_free_pairs_do_not_depend_on_the_poses():
    """A label-free run's pairs read no pose: the same cache with every pose removed (NaN) gives identical
    batches, with the curriculum and the capture-order gap too (the curriculum then has nothing to act on: all
    pairs are in the first bin)."""
    from cogpose.data.view_cache import CachedPairDataset

    g = torch.Generator().manual_seed(0)
    n_views, n_pts = 10, 96
    poses = torch.eye(4).repeat(n_views, 1, 1)
    poses[:, :3, 3] = torch.randn(n_views, 3, generator=g) * 100
    data = {"points": torch.randn(n_views, n_pts, 3, generator=g) * 50,
            "valid": torch.ones(n_views, n_pts, dtype=torch.bool), "feats": torch.randn(n_views, n_pts, 8, generator=g),
            "pose": poses, "obj_id": torch.tensor([1] * 5 + [2] * 5),
            "name": [f"o{i // 5}/{i:02d}" for i in range(n_views)]}  # fmt: skip
    blind = {**data, "pose": torch.full_like(poses, float("nan"))}
    for opts in ({}, {"max_index_gap": 2}, {"curriculum": [[0, 30.0], [6, 180.0]]}):
        a = list(CachedPairDataset(data, n_fine=64, n_coarse=16, pairs_per_epoch=12, ignore_poses=True, **opts))
        b = list(CachedPairDataset(blind, n_fine=64, n_coarse=16, pairs_per_epoch=12, ignore_poses=True, **opts))
        assert len(a) == len(b) == 12
        for x, y in zip(a, b):
            assert x.keys() == y.keys() and "T_q_r" not in x
            for k in x:
                assert torch.equal(x[k], y[k]), (opts, k)
