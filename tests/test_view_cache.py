"""Per-view cache of points + frozen backbone features, the cached pair sampler and training from it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cogpose.errors import InputError

pytest.importorskip("open3d")
pytest.importorskip("pycocotools")
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    from cogpose.synth.writer import SynthConfig, generate

    out = tmp_path_factory.mktemp("vc") / "synth"
    generate(SynthConfig(out=str(out), num_images=12, views_per_object=6, views_per_scene=3, images_per_shard=6,
                         width=240, height=180, seed=3, max_distractors=1), progress=False)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def xfeat():
    from cogpose.features import build_backbone

    return build_backbone("xfeat_mnv2").eval()


@pytest.fixture(scope="module")
def cache(shards, xfeat) -> Path:
    from cogpose.data.view_cache import build_view_cache

    return build_view_cache(shards, xfeat, "xfeat_mnv2", n_store=256, image_size=112, progress=False)


def test_cache_holds_the_views_features_and_resumes(shards, cache, xfeat):
    from cogpose.data.sampling import crop_around_mask
    from cogpose.data.view_cache import build_view_cache, load_view_cache
    from cogpose.eval.wide import load_shard_views
    from cogpose.geometry.pointcloud import backproject

    data = load_view_cache(cache)
    V = len(data["name"])
    assert V >= 12 and data["points"].shape == (V, 256, 3) and data["feats"].shape == (V, 256, xfeat.dim)
    assert data["feats"].dtype == torch.float16 and data["meta"]["backbone"] == "xfeat_mnv2"
    # the cached features of a view are the backbone's features at its stored points
    view = next(v for v in load_shard_views(shards, targets_only=True) if v.name == data["name"][0])
    pts, uv = backproject(view.depth, view.K, view.mask)
    stored = data["points"][0][data["valid"][0]].numpy()
    d = np.linalg.norm(stored[:, None] - pts[None, ::7], axis=-1).min(1)
    idx = [int(np.argmin(np.linalg.norm(pts - p, axis=1))) for p in stored[:32]]
    assert np.allclose(pts[idx], stored[:32], atol=1e-4)
    crop, uv_crop = crop_around_mask(view.rgb, view.mask, uv[idx], size=112)
    with torch.no_grad():
        f = xfeat(torch.from_numpy(crop[None]), torch.from_numpy(uv_crop[None]))[0]
    assert torch.allclose(f, data["feats"][0][:32].float(), atol=2e-2, rtol=1e-2)
    assert d.max() < 50  # all stored points lie on the view's cloud (coarse check on a subsample)
    # resume: a removed shard file is rebuilt identically; other parameters are refused
    target = sorted(cache.glob("shard-*.pt"))[-1]
    before = torch.load(target, weights_only=False)
    target.unlink()
    build_view_cache(shards, xfeat, "xfeat_mnv2", n_store=256, image_size=112, progress=False)
    after = torch.load(target, weights_only=False)
    assert after["name"] == before["name"] and torch.equal(after["points"], before["points"])
    with pytest.raises(InputError, match="other parameters"):
        build_view_cache(shards, xfeat, "xfeat_mnv2", n_store=128, image_size=112, progress=False)


def test_cached_pairs_deterministic_binned_and_consistent(cache):
    from cogpose.data.view_cache import CachedPairDataset, load_view_cache

    data = load_view_cache(cache)
    ds = CachedPairDataset(data, n_fine=128, n_coarse=32, pairs_per_epoch=24, seed=5, max_rotation_deg=60.0,
                           bin_weights=[1, 1, 1, 1, 1])
    a, b = list(ds), list(ds)
    assert len(a) == 24
    for x, y in zip(a, b):
        assert all(torch.equal(x[k], y[k]) for k in x)
    ds.set_epoch(1)
    assert not all(torch.equal(x["T_q_r"], y["T_q_r"]) for x, y in zip(a, list(ds)))
    for s in a:
        assert s["q_points"].shape == (128, 3) and s["q_feats"].shape == (128, data["feats"].shape[-1])
        assert s["q_coarse_idx"].shape == (32,) and s["q_valid"].any()
        R = s["T_q_r"][:3, :3].double()
        ang = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(R)) - 1) / 2))))
        assert ang < 60.0 + 1e-3  # curriculum cap (bins 0-30 and 30-60 only)
    # the GT transform maps the reference's object pose onto the query's
    s = a[0]
    stored = [data["points"][i][data["valid"][i]] for i in range(len(data["name"]))]
    iq = [i for i, p in enumerate(stored) if torch.isin(s["q_points"][s["q_valid"]][:, 0], p[:, 0]).all()]
    ir = [i for i, p in enumerate(stored) if torch.isin(s["r_points"][s["r_valid"]][:, 0], p[:, 0]).all()]
    assert iq and ir  # the sampled points are points of one stored view each
    T = data["pose"][iq[0]] @ torch.linalg.inv(data["pose"][ir[0]])
    assert torch.allclose(T.float(), s["T_q_r"], atol=1e-3)
    counts = ds.pair_counts()
    assert len(counts) == 5 and sum(counts) > 0
    with pytest.raises(InputError, match="n_fine"):
        CachedPairDataset(data, n_fine=512, n_coarse=32)
    with pytest.raises(InputError, match="bin_weights"):
        CachedPairDataset(data, n_fine=128, n_coarse=32, bin_weights=[1, 1])


def _tiny_run_config(source: Path, run: Path, pairs: int, val_pairs: int, steps: int) -> dict:
    """A tiny network trained and validated on the cache(s) of ``source`` (a shard or cache folder)."""
    from cogpose.train.trainer import load_run_config

    repo = Path(__file__).resolve().parents[1]
    return load_run_config(repo / "configs" / "train_cpu_small.yaml", [
        f"data.train=[{source}]", f"data.val=[{source}]", "data.num_workers=0",
        f"data.cache={{enabled: true, pairs_per_epoch: {pairs}, val_pairs: {val_pairs}}}",
        "data.reader={n_fine: 128, n_coarse: 32}", "model.hidden_dim=16", "model.embedding.dim=16",
        "model.local_k=8", "model.coarse.num_blocks=1", "model.fine.num_blocks=1", "model.semantic.dim=8",
        "train.threads=1", "train.batch_size=2", "train.progress=false", f"train.max_steps={steps}", "train.val_every=2",
        f"train.val_pairs={val_pairs}", "train.val_batch_size=2", f"run.dir={run}",
    ])  # fmt: skip


def test_training_from_the_cache_runs_and_logs_the_inlier_ratio(shards, cache, tmp_path):
    from cogpose.train.logging import read_metrics
    from cogpose.train.trainer import train

    run = tmp_path / "run"
    cfg = _tiny_run_config(shards, run, pairs=6, val_pairs=4, steps=4)
    summary = train(cfg, run)
    assert summary["step"] == 4
    m = read_metrics(run / "metrics.csv")
    assert "inlier_ratio" in m and all(0.0 <= v <= 1.0 for v in m["inlier_ratio"])
    assert all(math.isfinite(v) for v in m["loss"])
    v = read_metrics(run / "val_metrics.csv")
    assert v["n_pairs"][0] == 4.0
    # no cache for the backbone: one clear error naming the command that builds it
    cfg["backbone"] = {"name": "none"}
    cfg["model"]["feat_dim"] = 0
    with pytest.raises(InputError, match="cache-views"):
        train(cfg, tmp_path / "run2")


def _pseudo_pose_run(shards: Path, tmp_path: Path, monkeypatch, pseudo: str, pairs: int, batch: int) -> tuple[Path, list]:
    """A 2-step pseudo-pose run of a tiny network (``train.pseudo_pose={...pseudo}``) -> (run folder, the
    ``(T_q_r, has_gt)`` of every batch the losses saw)."""
    import cogpose.losses as L
    from cogpose.train.trainer import load_run_config, train

    seen = []
    real = L.compute_losses

    def spy(out, batch, conf=None):
        seen.append((batch["T_q_r"].clone(), batch["has_gt"].clone()))
        return real(out, batch, conf)

    monkeypatch.setattr(L, "compute_losses", spy)
    repo = Path(__file__).resolve().parents[1]
    run = tmp_path / "run"
    cfg = load_run_config(repo / "configs" / "train_cpu_small.yaml", [
        f"data.train=[{shards}]", "data.num_workers=0", "data.val=[]",
        f"data.cache={{enabled: true, pairs_per_epoch: {pairs}}}", "data.reader={n_fine: 128, n_coarse: 32}",
        "model.hidden_dim=16", "model.embedding.dim=16", "model.local_k=8", "model.coarse.num_blocks=1",
        "model.fine.num_blocks=1", "model.semantic.dim=8", "loss.supervised=true", "loss.gamma_match=1.0",
        "loss.conf_label=gt_overlap", f"train.pseudo_pose={{enabled: true, n_hypotheses: 16, {pseudo}}}",
        "train.threads=1", f"train.batch_size={batch}", "train.progress=false", "train.max_steps=2", f"run.dir={run}",
    ])  # fmt: skip
    assert train(cfg, run)["step"] == 2
    return run, seen


def test_pseudo_pose_self_training_reads_no_gt(shards, cache, tmp_path, monkeypatch):
    """train.pseudo_pose: the losses see the estimator's pose, never the batch's GT (GT only in monitoring)."""
    from cogpose.train.logging import read_metrics

    run, seen = _pseudo_pose_run(shards, tmp_path, monkeypatch, "min_score: 0.0", pairs=6, batch=2)
    m = read_metrics(run / "metrics.csv")
    assert all(0.0 <= v <= 1.0 for v in m["pseudo_accept"]) and all(math.isfinite(v) for v in m["pseudo_err_deg"])
    assert len(seen) == 2
    from cogpose.data.view_cache import CachedPairDataset

    gts = [s["T_q_r"] for s in CachedPairDataset(cache, n_fine=128, n_coarse=32, pairs_per_epoch=6)]
    for T, has in seen:
        assert bool(has.all())  # min_score 0: every pseudo pose is used
        # the pose the losses saw is the estimator's, not any GT of the data
        assert all(not torch.allclose(T[i], g, atol=1e-3) for i in range(len(T)) for g in gts)


def test_pseudo_pose_max_angle_accepts_only_near_estimates(shards, cache, tmp_path, monkeypatch):
    """train.pseudo_pose.max_angle_deg: a pseudo pose is used iff its own rotation angle is at most the bound (a
    label-free filter: the estimate, not any GT, decides)."""
    _, seen = _pseudo_pose_run(shards, tmp_path, monkeypatch, "min_score: 0.0, max_angle_deg: 60.0", pairs=8, batch=4)
    angles, used = [], []
    from cogpose.geometry.transforms import rotation_error_deg

    for T, has in seen:
        angles += rotation_error_deg(torch.eye(3).expand(len(T), 3, 3), T[:, :3, :3]).tolist()
        used += has.tolist()
    assert len(angles) == 8
    assert any(used) and not all(used), angles  # the bound splits this draw (seeded)
    for a, u in zip(angles, used):
        if abs(a - 60.0) > 0.1:  # float32 round-off at the bound
            assert u == (a <= 60.0), (a, u)


def test_cache_views_with_describes_the_same_points_anew(shards, cache, xfeat):
    """The feature yardstick's other backbones: chosen views of a cache run again through a backbone give the
    cache's own points, and with the cache's backbone its own features."""
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import cache_views_with

    data = load_view_cache(cache)
    views = [0, 3, len(data["name"]) - 1]
    sub, index = cache_views_with(data, views, shards, xfeat)
    assert sorted(index) == views and sorted(index.values()) == [0, 1, 2]
    order = list(index)
    assert [sub["name"][index[v]] for v in order] == [data["name"][v] for v in order]
    assert torch.equal(sub["points"], data["points"][order])
    torch.testing.assert_close(sub["feats"].float(), data["feats"][order].float(), atol=2e-3, rtol=0)
    broken = {**data, "name": list(data["name"])}
    broken["name"][0] = "999999_999999/0"
    with pytest.raises(InputError, match="not found"):
        cache_views_with(broken, [0], shards, xfeat)


def test_feature_yardstick_script_runs_with_other_rows(shards, cache, tmp_path):
    """benchmarks/bench_feature_match.py on a tiny render: the frozen, FPFH, rectified-patch and oracle rows, the
    table and the plot (the numbers themselves are the benchmark's; here only that every row is scored)."""
    import json
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_feature_match.py"
    if not script.is_file():
        pytest.skip("benchmarks/ is not part of an installed package")
    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import save_backbone_weights

    same = tmp_path / "same.pt"  # a "fine-tuned" file with the pretrained weights: its row must be the frozen one
    save_backbone_weights(build_backbone("xfeat_mnv2"), same, {})
    out = tmp_path / "fm.png"
    res = subprocess.run([sys.executable, str(script), "--cache", str(cache), "--shards", str(shards), "--per-bin", "2",
                          "--ycbv", "", "--rectified", "--backbones", f"tuned=xfeat_mnv2:finetuned={same}", "--inplane", "2",
                          "--out", str(out)], capture_output=True, text=True, timeout=900, cwd=script.parent)  # fmt: skip
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert {"xfeat_mnv2 (frozen)", "fpfh", "rectified patches", "image-plane patches (control)",
            "rectified patches -> XFeat", "oracle (GT object coords)", "tuned", "tuned + xfeat_mnv2",
            "xfeat_mnv2 + in-plane search (2)"} <= set(rows)
    assert rows["tuned"]["bins"] == pytest.approx(rows["xfeat_mnv2 (frozen)"]["bins"], abs=0.02, nan_ok=True)
    scored = [v for r in rows.values() for v in r["bins"].values() if v == v]  # not NaN
    assert scored and all(0.0 <= v <= 1.0 for v in scored)
    assert out.is_file() and out.with_suffix(".md").read_text().startswith("| feature |")


def test_pair_feature_shares_are_the_extractor_shares(cache):
    """cogpose.eval.feature_match.pair_feature_shares with each pair given the cache's own features scores exactly
    what feature_inlier_shares does with the identity extractor; random features score below them."""
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import feature_inlier_shares, pair_feature_shares, select_cache_pairs

    c = load_view_cache(cache)
    pairs = select_cache_pairs(c, 3, seed=0)
    assert pairs
    own = {(q, r): (c["feats"][q], c["feats"][r]) for q, r, _ in pairs}
    assert pair_feature_shares(c, pairs, own) == pytest.approx(feature_inlier_shares(lambda p, v, f: f, c, pairs),
                                                               abs=0.0, nan_ok=True)
    g = torch.Generator().manual_seed(0)
    noise = {k: (torch.randn(v[0].shape, generator=g), torch.randn(v[1].shape, generator=g)) for k, v in own.items()}
    assert pair_feature_shares(c, pairs, noise)["all"] < pair_feature_shares(c, pairs, own)["all"]


def test_the_feature_yardstick_sizes_by_the_objects_diameter(cache):
    """The share's distance is 0.1 x the object's diameter once it is attached (a larger diameter: a looser
    distance, a share at least as large; a tiny one: none right), and a cache without one uses the reference cloud's
    robust extent, which stray background points do not inflate; an object without a diameter is refused."""
    from cogpose.data.view_cache import load_view_cache
    from cogpose.errors import InputError
    from cogpose.eval.feature_match import attach_diameters, feature_inlier_shares, select_cache_pairs

    c = load_view_cache(cache)
    pairs = select_cache_pairs(c, 3, seed=0)
    ids = sorted({int(i) for i in c["obj_id"].tolist()})
    g = torch.Generator().manual_seed(0)
    noisy = {**c, "feats": c["feats"].float() + 0.3 * torch.randn(c["feats"].shape, generator=g)}

    def share(diameter: float) -> float:
        return feature_inlier_shares(lambda p, v, f: f, attach_diameters(noisy, {str(i): {"diameter": diameter}
                                                                                 for i in ids}), pairs)["all"]

    assert share(1e-3) != share(1e-3)  # NaN: no query point has a partner that near
    assert share(50.0) <= share(500.0) and share(500.0) > 0
    # the robust fallback: a few far points added to every view change nothing
    base = feature_inlier_shares(lambda p, v, f: f, noisy, pairs)["all"]
    far = noisy["points"].clone()
    far[:, :3] += torch.tensor([0.0, 0.0, 2000.0])
    assert feature_inlier_shares(lambda p, v, f: f, {**noisy, "points": far}, pairs)["all"] == pytest.approx(base, abs=0.05)
    with pytest.raises(InputError, match="no diameter"):
        attach_diameters(c, {})


def test_robust_extent_ignores_stray_points_and_keeps_clean_clouds():
    import numpy as np

    from cogpose.errors import InputError
    from cogpose.geometry.pointcloud import robust_extent

    g = np.random.default_rng(0)
    sphere = g.normal(size=(1000, 3))
    sphere = 50 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    plain = 2 * np.linalg.norm(sphere - sphere.mean(0), axis=1).max()
    assert robust_extent(sphere) == pytest.approx(plain, rel=1e-9) and plain == pytest.approx(100.0, rel=0.1)
    stray = np.concatenate([sphere, g.normal(size=(40, 3)) * 5 + [0, 0, 600]])  # 4 % background points
    assert robust_extent(stray) == pytest.approx(plain, rel=0.05)
    assert 2 * np.linalg.norm(stray - stray.mean(0), axis=1).max() > 5 * 100  # what a plain extent gives
    rod = np.stack([np.linspace(-100, 100, 500), np.zeros(500), np.zeros(500)], 1)
    assert robust_extent(torch.from_numpy(rod)) == pytest.approx(200.0, rel=0.01)
    assert robust_extent(np.zeros((0, 3))) == 0.0
    with pytest.raises(InputError, match=r"\[N, 3\]"):
        robust_extent(np.zeros((5, 2)))


def test_feature_yardstick_novel_view_rows_with_a_geometry_descriptor(shards, cache, tmp_path):
    """bench_feature_match.py --novel-views with a geometry-only descriptor: the search's rows and the same rows
    with the descriptor beside the chosen rendering's features, each scored, the descriptor's time added."""
    import json
    import subprocess
    import sys

    from cogpose.features.point_descriptor import PointDescriptor, save_descriptor

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_feature_match.py"
    if not script.is_file():
        pytest.skip("benchmarks/ is not part of an installed package")
    torch.manual_seed(0)
    geo = save_descriptor(PointDescriptor({"d_in": 0, "width": 8, "d_out": 8}).eval(), tmp_path / "g.pt", meta={})
    out = tmp_path / "nv.png"
    res = subprocess.run([sys.executable, str(script), "--cache", str(cache), "--shards", str(shards), "--per-bin", "1",
                          "--ycbv", "", "--no-baselines", "--novel-views", "--descriptors", f"g={geo}",
                          "--out", str(out)], capture_output=True, text=True, timeout=900, cwd=script.parent)  # fmt: skip
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    for label in ("novel views of the reference", "novel views, refined by the query's camera"):
        alone, beside = rows[f"xfeat_mnv2 + {label}"], rows[f"g + {label}"]
        scored = [v for v in beside["bins"].values() if v == v]
        assert scored and all(0.0 <= v <= 1.0 for v in scored)
        assert beside["ms_per_view"] > alone["ms_per_view"] and beside["params"] > 0


def test_bench_feature_match_novel_views_with_another_backbone_and_grid(shards, cache, tmp_path):
    """--novel-backbone names the rows and describes both views; --novel-search sets the search's grid; an option
    the search does not have is refused by name."""
    import json
    import subprocess
    import sys

    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import save_backbone_weights

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_feature_match.py"
    if not script.is_file():
        pytest.skip("benchmarks/ is not part of an installed package")
    same = tmp_path / "same.pt"
    save_backbone_weights(build_backbone("xfeat_mnv2"), same, {})
    out = tmp_path / "nv.png"
    base = [sys.executable, str(script), "--cache", str(cache), "--shards", str(shards), "--per-bin", "1", "--ycbv", "",
            "--no-baselines", "--novel-views", "--novel-backbone", f"same=xfeat_mnv2:finetuned={same}", "--out", str(out)]
    res = subprocess.run([*base, "--novel-search", "tilts=[40]", "azimuths=4", "rolls=1"], capture_output=True,
                         text=True, timeout=900, cwd=script.parent)  # fmt: skip
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert set(rows) == {"same + novel views of the reference", "same + novel views, refined by the query's camera"}
    assert all(0.0 <= v <= 1.0 for r in rows.values() for v in r["bins"].values() if v == v)
    bad = subprocess.run([*base, "--novel-search", "tilt=[40]"], capture_output=True, text=True, timeout=900,
                         cwd=script.parent)  # fmt: skip
    assert bad.returncode != 0 and "['tilt']: not NovelViewSearch options" in bad.stderr


def test_widest_gt_bin_is_drawn_at_180_deg():
    """max_rotation_deg 180 (the curricula's end) draws the 120-180 deg bin too (its upper edge is 180.01)."""
    from cogpose.data.view_cache import CachedPairDataset

    from cogpose.geometry.transforms import axis_angle_to_matrix

    g = torch.Generator().manual_seed(0)
    n = 6
    pose = torch.eye(4).repeat(n, 1, 1)
    # rotations about z by 0, 30, ..., 150 deg: pairs (0, 5), (0, 4), (1, 5) are >= 120 deg apart
    pose[:, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.radians(30.0 * i)] for i in range(n)]))
    data = {"points": torch.randn(n, 64, 3, generator=g) * 50, "valid": torch.ones(n, 64, dtype=torch.bool),
            "feats": torch.randn(n, 64, 8, generator=g), "pose": pose, "obj_id": torch.ones(n, dtype=torch.int64),
            "name": [f"000000_{i:06d}/0" for i in range(n)]}  # fmt: skip
    rng = np.random.default_rng(0)
    ds = CachedPairDataset(data, n_fine=32, n_coarse=8, bin_weights=(0, 0, 0, 0, 1), max_rotation_deg=180.0)
    P = data["pose"].double()
    for _ in range(10):
        q, r = ds.draw(rng, 0)
        c = (torch.trace(P[q, :3, :3] @ P[r, :3, :3].T) - 1) / 2
        assert math.degrees(math.acos(float(c.clamp(-1, 1)))) >= 120.0 - 1e-3
    with pytest.raises(InputError, match="no pair"):
        CachedPairDataset(data, n_fine=32, n_coarse=8, bin_weights=(0, 0, 0, 0, 1), max_rotation_deg=150.0).draw(rng, 0)


def test_described_cache_is_what_the_described_backbone_computes(shards, cache, xfeat, tmp_path):
    """`cogpose cache-views --point-descriptor`: the cached features are the base cache's followed by the point
    descriptor of the same points, equal to what the estimator's point-described backbone computes on them; the
    copy resumes, and a training run reads it with the widened network."""
    from cogpose.data.view_cache import load_view_cache
    from cogpose.eval.feature_match import cache_views_with
    from cogpose.features.described import PointDescribedBackbone, build_point_described, describe_view_cache
    from cogpose.features.point_descriptor import PointDescriptor, save_descriptor

    torch.manual_seed(0)
    weights = save_descriptor(PointDescriptor({"d_in": 0, "width": 8, "d_out": 6}), tmp_path / "desc.pt")
    out = describe_view_cache(cache, weights, xfeat, out=tmp_path / "cache_d", progress=False)
    base, desc = load_view_cache(cache), load_view_cache(out)
    assert desc["meta"]["backbone"] == "xfeat_mnv2+geom" and desc["feats"].shape[-1] == base["feats"].shape[-1] + 6
    assert torch.equal(desc["feats"][..., :192], base["feats"]) and torch.equal(desc["points"], base["points"])
    wrapped = build_point_described(xfeat, weights)
    assert isinstance(wrapped, PointDescribedBackbone) and wrapped.dim == 198 and wrapped.parts[-1] == ("geom", 6)
    views = [0, len(desc["name"]) - 1]
    sub, index = cache_views_with(base, views, shards, wrapped)
    order = list(index)
    torch.testing.assert_close(sub["feats"].float(), desc["feats"][order].float(), atol=2e-3, rtol=0)
    # the appended part has the weight of one of xfeat_mnv2's three parts
    norms = desc["feats"][..., 192:].float().norm(dim=-1)[desc["valid"]]
    torch.testing.assert_close(norms, torch.full_like(norms, 3 ** -0.5), atol=2e-3, rtol=0)
    stamp = {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*.pt")}
    describe_view_cache(cache, weights, xfeat, out=out, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*.pt")} == stamp
    with pytest.raises(InputError, match="needs the points"):
        wrapped(torch.zeros(1, 112, 112, 3, dtype=torch.uint8), torch.zeros(1, 4, 2))

    from cogpose.train.trainer import load_run_config, train

    repo = Path(__file__).resolve().parents[1]
    cfg = load_run_config(repo / "configs" / "train_cpu_small.yaml", [
        f"data.train=[{out}]", f"data.val=[{out}]", "data.num_workers=0",
        "data.cache={enabled: true, pairs_per_epoch: 4, val_pairs: 2}", f"backbone={{name: xfeat_mnv2, point_descriptor: {weights}}}",
        "data.reader={n_fine: 128, n_coarse: 32}", "model.hidden_dim=16", "model.embedding.dim=16",
        "model.local_k=8", "model.coarse.num_blocks=1", "model.fine.num_blocks=1", "model.semantic.dim=8",
        "train.threads=1", "train.batch_size=2", "train.progress=false", "train.max_steps=2", "train.val_every=2",
        "train.val_pairs=2", "train.val_batch_size=2", f"run.dir={tmp_path / 'run'}",
    ])  # fmt: skip
    assert train(cfg, tmp_path / "run")["step"] == 2


def test_descriptor_trained_with_the_network_from_the_base_cache(shards, cache, xfeat, tmp_path):
    """`train.tune_descriptor`: a run reads the *base* cache, describes each view from its stored points every
    step (the same columns as the described cache, whichever subset a step draws), trains the descriptor through
    the network's losses, keeps its weights in the training checkpoints (resume) and exports them."""
    from cogpose.data.view_cache import CachedPairDataset, load_view_cache
    from cogpose.features.described import append_described, build_point_described, describe_view_cache
    from cogpose.features.point_descriptor import PointDescriptor, descriptor_payload, save_descriptor
    from cogpose.inference.checkpoint import load_checkpoint
    from cogpose.train.checkpoint import load_training_checkpoint
    from cogpose.train.trainer import load_run_config, train

    torch.manual_seed(1)
    weights = save_descriptor(PointDescriptor({"d_in": 0, "width": 8, "d_out": 6}), tmp_path / "desc.pt")
    described = describe_view_cache(cache, weights, xfeat, out=tmp_path / "cache_d", progress=False)
    wrapped = build_point_described(xfeat, weights)
    # live columns of the base cache's samples == the described cache's samples (same pairs and subsets)
    kw = dict(n_fine=96, n_coarse=16, pairs_per_epoch=3, seed=3)
    live = CachedPairDataset(load_view_cache(cache), stored_points=True, **kw)
    ref = CachedPairDataset(load_view_cache(described), **kw)
    gen_a, gen_b = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    pairs = [live.draw(np.random.default_rng(0), 0) for _ in range(2)]
    a, b = live.samples(pairs, gen_a), ref.samples(pairs, gen_b)
    batch = {k: torch.stack([s[k] for s in a]) for k in a[0]}
    assert batch["q_feats"].shape[-1] == 192 and batch["q_sel"].shape == (2, 96)
    with torch.no_grad():
        append_described(batch, wrapped)
    torch.testing.assert_close(batch["q_feats"], torch.stack([s["q_feats"] for s in b]), atol=2e-3, rtol=0)
    torch.testing.assert_close(batch["r_feats"], torch.stack([s["r_feats"] for s in b]), atol=2e-3, rtol=0)

    repo = Path(__file__).resolve().parents[1]
    run = tmp_path / "run"
    over = [
        f"data.train=[{cache}]", f"data.val=[{cache}]", "data.num_workers=0",
        "data.cache={enabled: true, pairs_per_epoch: 4, val_pairs: 2}", f"backbone={{name: xfeat_mnv2, point_descriptor: {weights}}}",
        "data.reader={n_fine: 96, n_coarse: 16}", "model.hidden_dim=16", "model.embedding.dim=16",
        "model.local_k=8", "model.coarse.num_blocks=1", "model.fine.num_blocks=1", "model.semantic.dim=8",
        "train.threads=1", "train.batch_size=2", "train.progress=false", "train.val_every=2", "train.lr=1e-2",
        "train.val_pairs=2", "train.val_batch_size=2", f"run.dir={run}", "train.tune_descriptor=true",
        "train.ckpt_every=1", f"export.path={tmp_path / 'cog_tuned.pt'}",
    ]  # fmt: skip
    assert train(load_run_config(repo / "configs" / "train_cpu_small.yaml", over + ["train.max_steps=2"]), run)["step"] == 2
    state = load_training_checkpoint(run / "checkpoints" / "last.pt")
    start = descriptor_payload(weights)["model"]
    moved = [k for k, v in state["descriptor"]["model"].items() if not torch.equal(v, start[k])]
    assert moved, "the descriptor's weights did not move"
    out = train(load_run_config(repo / "configs" / "train_cpu_small.yaml", over + ["train.max_steps=3"]), run, resume=True)
    assert out["step"] == 3
    state3 = load_training_checkpoint(run / "checkpoints" / "last.pt")
    exported = load_checkpoint(tmp_path / "cog_tuned.pt")
    emb = exported["backbone_opts"]["point_descriptor"]["model"]
    assert all(torch.equal(emb[k], v) for k, v in state3["descriptor"]["model"].items())
    assert any(not torch.equal(emb[k], v) for k, v in state["descriptor"]["model"].items())
    # a run started from the exported network starts from its descriptor, not from the weights file's
    run3 = tmp_path / "run3"
    train(load_run_config(repo / "configs" / "train_cpu_small.yaml", over + [
        "train.max_steps=1", "train.lr=0.0", f"run.dir={run3}", f"train.init_from={tmp_path / 'cog_tuned.pt'}",
        f"export.path={tmp_path / 'cog_3.pt'}"]), run3)  # fmt: skip
    kept = load_training_checkpoint(run3 / "checkpoints" / "last.pt")["descriptor"]["model"]
    assert all(torch.equal(kept[k], v) for k, v in emb.items())
    with pytest.raises(InputError, match="no point descriptor"):
        train(load_run_config(repo / "configs" / "train_cpu_small.yaml", [o for o in over if not o.startswith("backbone=")]
                              + ["train.max_steps=1", f"run.dir={tmp_path / 'run2'}"]), tmp_path / "run2")  # fmt: skip


def test_tuned_descriptor_stays_identical_over_two_ranks(cache, tmp_path):
    """`train.tune_descriptor` under DDP (2 gloo processes): the descriptor is outside the DDP module, so its
    gradients are averaged by the trainer; both ranks end with the same descriptor weights, and they moved."""
    import torch.multiprocessing as mp
    from test_ddp import _free_port, _worker

    from cogpose.features.point_descriptor import PointDescriptor, descriptor_payload, save_descriptor
    from cogpose.train.trainer import load_run_config

    torch.manual_seed(2)
    weights = save_descriptor(PointDescriptor({"d_in": 0, "width": 8, "d_out": 6}), tmp_path / "desc.pt")
    repo = Path(__file__).resolve().parents[1]
    cfg = load_run_config(repo / "configs" / "train_cpu_small.yaml", [
        f"data.train=[{cache}]", "data.val=[]", "data.num_workers=0",
        "data.cache={enabled: true, pairs_per_epoch: 8}", f"backbone={{name: xfeat_mnv2, point_descriptor: {weights}}}",
        "data.reader={n_fine: 64, n_coarse: 16}", "model.hidden_dim=16", "model.embedding.dim=16",
        "model.local_k=8", "model.coarse.num_blocks=1", "model.fine.num_blocks=1", "model.semantic.dim=8",
        "train.batch_size=4", "train.progress=false", "train.max_steps=2", "train.lr=1e-2", "train.device=cpu",
        f"run.dir={tmp_path / 'run'}", "train.tune_descriptor=true", "train.ckpt_every=0",
    ])  # fmt: skip
    mp.spawn(_worker, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{i}.pt", weights_only=False) for i in (0, 1))
    assert r0["summary"]["world"] == 2 and r0["descriptor"]
    start = descriptor_payload(weights)["model"]
    for k, v in r0["descriptor"].items():
        assert torch.equal(v, r1["descriptor"][k]), k
    assert any(not torch.equal(v, start[k]) for k, v in r0["descriptor"].items())


def test_rolled_caches_feed_the_in_plane_search_in_training(shards, cache, xfeat, tmp_path):
    """`cogpose cache-views --roll 180` describes the same points of the crops turned half round; the dataset hands
    the query's rotated features beside its own, and a run with data.cache.inplane=2 trains on the chosen ones."""
    import math

    from cogpose.cli import main as cli_main
    from cogpose.data.view_cache import CachedPairDataset, load_view_cache, rolled_name
    from cogpose.features.inplane import RotatedBackbone
    from cogpose.train.logging import read_metrics
    from cogpose.train.trainer import load_run_config, train

    assert rolled_name("xfeat_mnv2", 180) == "xfeat_mnv2+roll180" and rolled_name("x", -90) == "x+roll270"
    with pytest.raises(InputError, match="whole degrees"):
        rolled_name("x", 12.5)
    repo = Path(__file__).resolve().parents[1]
    over = [f"data.train=[{shards}]", f"data.val=[{shards}]", "data.num_workers=0",
            "data.cache={enabled: true, pairs_per_epoch: 6, val_pairs: 4, inplane: 2}",
            "data.reader={n_fine: 128, n_coarse: 32}", "model.hidden_dim=16", "model.embedding.dim=16",
            "model.local_k=8", "model.coarse.num_blocks=1", "model.fine.num_blocks=1", "model.semantic.dim=8",
            "train.threads=1", "train.batch_size=2", "train.progress=false", "train.max_steps=2", "train.val_every=2",
            "train.val_pairs=4", "train.val_batch_size=2"]  # fmt: skip
    with pytest.raises(InputError, match="--roll 180"):  # not built yet: the error names the command
        train(load_run_config(repo / "configs" / "train_cpu_small.yaml", over + [f"run.dir={tmp_path / 'r0'}"]),
              tmp_path / "r0")
    assert cli_main(["cache-views", str(shards), "--roll", "180", "--n-store", "256", "--image-size", "112",
                     "--no-progress"]) == 0  # fmt: skip
    base = load_view_cache(cache)
    rolled = load_view_cache(cache.parent / "cache_xfeat_mnv2+roll180")
    assert torch.equal(rolled["points"], base["points"]) and rolled["name"] == base["name"]
    assert not torch.allclose(rolled["feats"], base["feats"])  # the backbone is not invariant to a half turn
    # the same as describing the views with the rotated backbone directly
    from cogpose.eval.feature_match import cache_views_with

    sub, index = cache_views_with(base, [0, 1], shards, RotatedBackbone(xfeat, math.pi))
    assert torch.allclose(sub["feats"].float(), rolled["feats"][list(index)].float(), atol=1e-2)
    ds = CachedPairDataset(base, n_fine=128, n_coarse=32, pairs_per_epoch=4, seed=0, rolled=[rolled])
    plain = CachedPairDataset(base, n_fine=128, n_coarse=32, pairs_per_epoch=4, seed=0)
    for a, b in zip(ds, plain):
        assert a["q_feats_rolled"].shape == (1, 128, base["feats"].shape[-1])
        assert torch.equal(a["q_feats"], b["q_feats"]) and torch.equal(a["q_points"], b["q_points"])
    with pytest.raises(InputError, match="not the same views"):
        CachedPairDataset(base, n_fine=128, n_coarse=32, rolled=[{**rolled, "points": rolled["points"] + 1}])
    run = tmp_path / "run"
    summary = train(load_run_config(repo / "configs" / "train_cpu_small.yaml", over + [f"run.dir={run}"]), run)
    assert summary["step"] == 2 and all(math.isfinite(v) for v in read_metrics(run / "metrics.csv")["loss"])


def _two_pairs_one_rolled():
    """Two pairs of 64 points: pair 0's unrotated query features match the reference's (identity
    correspondences), pair 1's turned copy does. Returns points [2, 64, 3], r_feats, q_feats [2, 64, 16], the
    turned copies [2, 1, 64, 16] and the valid masks [2, 64]."""
    g = torch.Generator().manual_seed(0)
    P = torch.rand(2, 64, 3, generator=g) * 100
    r_feats = torch.randn(2, 64, 16, generator=g)
    noise = torch.randn(2, 64, 16, generator=g)
    q_feats = torch.stack([r_feats[0], noise[1]])
    rolled = torch.stack([noise[0], r_feats[1]])[:, None]
    return P, r_feats, q_feats, rolled, torch.ones(2, 64, dtype=torch.bool)


def test_choose_in_batch_takes_the_consistent_rotation():
    """The batch-level choice keeps, per pair, the query features whose matches agree on one pose."""
    from cogpose.features.inplane import InPlaneSearch, choose_in_batch

    P, r_feats, q_feats, rolled, valid = _two_pairs_one_rolled()
    batch = {"q_feats": q_feats, "q_feats_rolled": rolled, "r_feats": r_feats, "q_points": P, "r_points": P + 5.0,
             "q_valid": valid, "r_valid": valid}
    idx = choose_in_batch(batch, InPlaneSearch(angles=2, iters=50))
    assert idx.tolist() == [0, 1] and "q_feats_rolled" not in batch
    assert torch.equal(batch["q_feats"], r_feats)
    with pytest.raises(InputError, match="rotations"):
        choose_in_batch({**batch, "q_feats_rolled": rolled}, InPlaneSearch(angles=4))


def test_validation_gives_the_network_the_chosen_rotation(monkeypatch):
    """model_pose_fn with the trainer's search feeds the network the consistent query copy, as training does;
    without the search the unrotated query features go in."""
    from cogpose.features.inplane import InPlaneSearch
    from cogpose.train.validate import model_pose_fn

    P, r_feats, q_feats, rolled, valid = _two_pairs_one_rolled()
    seen: list[torch.Tensor] = []

    class Probe(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def forward(self, batch):
            seen.append(batch["q_feats"].clone())
            B = batch["q_points"].shape[0]
            return {"R": torch.eye(3).expand(B, 3, 3), "t": torch.zeros(B, 3)}

    def make():
        return {"q_feats": q_feats.clone(), "q_feats_rolled": rolled.clone(), "r_feats": r_feats, "q_points": P,
                "r_points": P + 5.0, "q_valid": valid, "r_valid": valid}

    monkeypatch.setattr("cogpose.train.validate.final_pose", lambda out: (out["R"], out["t"]))
    model_pose_fn(Probe(), None, inplane=InPlaneSearch(angles=2, iters=50))(make())
    model_pose_fn(Probe(), None)(make())
    assert torch.equal(seen[0], r_feats)
    assert torch.equal(seen[1], q_feats)


def test_novel_pair_cache_renders_the_reference_resumes_and_trains(shards, cache, xfeat, tmp_path):
    """``cache-views --novel-pairs``: every pair two views of an object of its own, the query's features masked,
    the reference's from a rendering (or its own); resumable per file; the trainer reads it as a cache."""
    from cogpose.data.view_cache import cache_shard_views, load_view_cache, view_sample
    from cogpose.features.novel_view import masked_crop_features
    from cogpose.train.novel_pairs import NovelPairConfig, build_novel_pair_cache
    from cogpose.train.trainer import train

    out = tmp_path / "pairs"
    conf = NovelPairConfig(pairs=6, per_file=4, own_share=0.0, jitter_deg=10.0)
    build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False)
    data, base = load_view_cache(out), load_view_cache(cache)
    assert len(data["name"]) == 12 and data["feats"].shape == (12, 256, xfeat.dim)
    assert data["obj_id"].tolist() == [i // 2 for i in range(12)]
    index = {n: i for i, n in enumerate(base["name"])}
    used = cache_shard_views(base, [index[n.split(":", 2)[2]] for n in data["name"]], shards)
    views = {base["name"][k]: v for k, v in used.items()}
    for i in range(0, 12, 2):
        (tq, nq), (tr, nr) = (data["name"][i].split(":", 2)[1:], data["name"][i + 1].split(":", 2)[1:])
        assert (tq, tr) == ("query", "reference") and nq != nr
        q, r = index[nq], index[nr]
        assert torch.equal(data["points"][i], base["points"][q]) and torch.equal(data["pose"][i + 1], base["pose"][r].double())
        masked = masked_crop_features(xfeat, views[nq].rgb, views[nq].mask, view_sample(views[nq], nq, 256, 0)[1], 112)[0]
        assert torch.allclose(data["feats"][i].float(), masked, atol=2e-2)  # float16 storage
    own = [masked_crop_features(xfeat, views[n].rgb, views[n].mask, view_sample(views[n], n, 256, 0)[1], 112)[0]
           for n in (data["name"][i].split(":", 2)[2] for i in range(1, 12, 2))]
    assert any(not torch.allclose(data["feats"][2 * k + 1].float(), f, atol=2e-2) for k, f in enumerate(own))
    # resume: a lost file is written again, identically; other parameters are refused
    first = torch.load(out / "shard-000001.pt", weights_only=False)
    (out / "shard-000001.pt").unlink()
    build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False)
    again = torch.load(out / "shard-000001.pt", weights_only=False)
    assert again["name"] == first["name"] and torch.equal(again["feats"], first["feats"])
    with pytest.raises(InputError, match="other parameters"):
        build_novel_pair_cache(cache, shards, out, xfeat, config=NovelPairConfig(pairs=6, per_file=4), progress=False)
    # the trainer reads the folder as a training source
    assert train(_tiny_run_config(out, tmp_path / "run", pairs=4, val_pairs=2, steps=2), tmp_path / "run")["step"] == 2


def test_novel_pairs_of_trained_weights_go_to_their_own_folder_and_record_them(shards, cache, xfeat, tmp_path):
    """``cache-views --novel-pairs --finetuned PATH``: the folder is named after the weights' folder (the frozen
    backbone's pairs stay), the options are recorded, a resume with other weights is refused, ``--finetuned``
    without ``--novel-pairs`` (it would overwrite the frozen view cache) is an error, and the command's pairs are
    the frozen backbone's pairs described by the trained weights."""
    import argparse

    from cogpose.commands import cache_views
    from cogpose.train.novel_pairs import NovelPairConfig, build_novel_pair_cache

    assert cache_views.novel_pairs_dir("d/train/", "xfeat_mnv2") == "d/train/pairs_xfeat_mnv2+novel"
    assert (cache_views.novel_pairs_dir("d/train", "xfeat_mnv2", "jitter", "state/backbone_novel/backbone.pt")
            == "d/train/pairs_xfeat_mnv2+novel+backbone_novel")
    out, conf = tmp_path / "pairs", NovelPairConfig(pairs=2, per_file=2, own_share=1.0)
    build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False, backbone_opts={"finetuned": "a/b.pt"})
    assert json.loads((out / "cache_meta.json").read_text())["backbone_opts"] == {"finetuned": "a/b.pt"}
    build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False, backbone_opts={"finetuned": "a/b.pt"})
    with pytest.raises(InputError, match="other parameters"):
        build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False, backbone_opts={"finetuned": "c.pt"})
    parser = argparse.ArgumentParser()
    cache_views.add_arguments(parser)
    with pytest.raises(SystemExit, match="--finetuned goes with --novel-pairs"):
        cache_views.run(parser.parse_args([str(shards), "--finetuned", "a/b.pt"]))
    # the command end to end: trained weights describe the same pairs otherwise than the frozen backbone
    from cogpose.data.view_cache import load_view_cache
    from cogpose.features import build_backbone
    from cogpose.train.backbone_tune import save_backbone_weights

    tuned = build_backbone("xfeat_mnv2").eval()
    with torch.no_grad():
        for prm in tuned.late_modules()[0].parameters():
            prm.mul_(-1.0)
    weights = tmp_path / "tuned_weights" / "backbone.pt"
    weights.parent.mkdir()
    save_backbone_weights(tuned, weights, {"step": 1})
    assert cache_views.run(parser.parse_args([str(shards), "--novel-pairs", "2", "--jitter", "10", "--no-progress",
                                              "--finetuned", str(weights)])) == 0
    made = Path(cache_views.novel_pairs_dir(str(shards), "xfeat_mnv2", "jitter", str(weights)))
    assert made.name == "pairs_xfeat_mnv2+novel+tuned_weights"
    assert json.loads((made / "cache_meta.json").read_text())["backbone_opts"] == {"finetuned": str(weights)}
    frozen = build_novel_pair_cache(cache, shards, tmp_path / "frozen", xfeat, progress=False,
                                    config=NovelPairConfig(pairs=2, jitter_deg=10.0))
    a, b = load_view_cache(made), load_view_cache(frozen)
    assert a["name"] == b["name"] and not torch.allclose(a["feats"].float(), b["feats"].float(), atol=1e-2)


def test_novel_pairs_of_the_search_share_their_reference_and_give_what_the_estimator_gives(shards, cache, xfeat,
                                                                                           tmp_path):
    """``mode="search"``: pairs in groups of one reference; its features are the candidate the search picks."""
    from cogpose.data.view_cache import cache_shard_views, load_view_cache, view_sample
    from cogpose.features.novel_view import NovelViewSearch
    from cogpose.train.novel_pairs import NovelPairConfig, build_novel_pair_cache, draw_grouped_pairs

    base = load_view_cache(cache)
    grouped = draw_grouped_pairs(base, 7, 3, (1, 1, 1, 1, 1), seed=2)
    assert grouped.shape == (7, 3) and len(set(grouped[:3, 1])) == 1 and len(set(grouped[3:6, 1])) == 1
    obj = base["obj_id"].numpy()
    assert all(obj[q] == obj[r] and q != r for q, r, _ in grouped)
    out = tmp_path / "search"
    conf = NovelPairConfig(pairs=4, per_file=3, mode="search", per_reference=2)  # files of 4 pairs: whole groups
    build_novel_pair_cache(cache, shards, out, xfeat, config=conf, progress=False)
    assert len(list(out.glob("shard-*.pt"))) == 1
    data = load_view_cache(out)
    names = [n.split(":", 2)[2] for n in data["name"]]
    assert names[1] == names[3] and data["name"][1].split(":")[1] == "reference"
    index = {n: i for i, n in enumerate(base["name"])}
    q, r = index[names[0]], index[names[1]]
    views = cache_shard_views(base, [q, r], shards)
    search = NovelViewSearch(image_size=112)
    nv = search.describe_reference(xfeat, views[r], base["points"][r].float(), view_sample(views[r], names[1], 256, 0)[1],
                                   base["valid"][r].bool())  # fmt: skip
    fq = search.describe_query(xfeat, views[q], view_sample(views[q], names[0], 256, 0)[1])
    vq = base["valid"][q].bool()
    k, _ = search.choose(fq[vq], base["points"][q][vq].float(), nv, base["points"][r].float())
    assert torch.allclose(data["feats"][1].float(), search.pick(nv, k), atol=2e-2)
    assert torch.allclose(data["feats"][0].float(), fq, atol=2e-2)


def test_object_views_and_view_pair_angles():
    from cogpose.data.view_cache import object_views, view_pair_angles
    from cogpose.geometry.transforms import axis_angle_to_matrix

    obj = np.array([3, 3, 5, 7, 7, 7])
    usable = np.array([True, True, True, True, False, True])
    assert [(o, idx.tolist()) for o, idx in object_views(obj, usable)] == [(3, [0, 1]), (7, [3, 5])]  # 5: one view
    R = torch.stack([axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(a)], dtype=torch.float64))
                     for a in (0.0, 30.0, 100.0)]).numpy()  # fmt: skip
    ang = view_pair_angles(R)
    np.testing.assert_allclose(ang, [[0, 30, 100], [30, 0, 70], [100, 70, 0]], atol=1e-4)
