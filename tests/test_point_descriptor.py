"""The learned point descriptor, its contrastive loss, the feature yardstick and the descriptor trainer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cogpose.errors import CheckpointError, InputError
from cogpose.eval.feature_match import feature_inlier_shares, nn_matches, select_cache_pairs
from cogpose.features.point_descriptor import (
    PointDescriptor,
    dilated,
    edge_ppf,
    load_descriptor,
    nearest,
    pca_normals,
    save_descriptor,
)
from cogpose.geometry.transforms import random_rotation
from cogpose.train.descriptor import infonce_loss


def _box_surface(n: int, gen: torch.Generator) -> torch.Tensor:
    """Points on three visible faces of a 80 x 60 x 40 mm box, 500 mm in front of the camera."""
    face = torch.randint(0, 3, (n,), generator=gen)
    u = torch.rand(n, 2, generator=gen)
    half = torch.tensor([40.0, 30.0, 20.0])
    p = (torch.rand(n, 3, generator=gen) * 2 - 1) * half
    for f in range(3):
        sel = face == f
        p[sel, f] = -half[f]
    del u
    return p + torch.tensor([0.0, 0.0, 500.0])


def test_descriptor_shapes_unit_rows_and_errors():
    m = PointDescriptor({"d_in": 8, "width": 16, "d_app": 8, "d_out": 12}).eval()
    pts = _box_surface(200, torch.Generator().manual_seed(0))[None].repeat(2, 1, 1)
    val = torch.ones(2, 200, dtype=torch.bool)
    val[1, 150:] = False
    out = m(pts, val, torch.randn(2, 200, 8))
    assert out.shape == (2, 200, 12)
    assert torch.allclose(out.norm(dim=-1), torch.ones(2, 200), atol=1e-5)
    with pytest.raises(InputError, match="feats"):
        m(pts, val)
    with pytest.raises(InputError, match="points"):
        m(pts[..., :2], val, torch.randn(2, 200, 8))
    with pytest.raises(InputError, match="valid"):
        m(pts, val.float(), torch.randn(2, 200, 8))
    with pytest.raises(InputError, match="unknown keys"):
        PointDescriptor({"widht": 3})


def test_descriptor_is_invariant_to_rotations_about_the_camera():
    """Edge features are point-pair features and normals face the camera: rotating the cloud about the camera
    centre (which keeps every normal's orientation) leaves the descriptor unchanged up to neighbour ties."""
    torch.manual_seed(0)
    m = PointDescriptor({"d_in": 0, "width": 16, "d_out": 8}).eval()
    pts = _box_surface(300, torch.Generator().manual_seed(1))[None].double().float()
    val = torch.ones(1, 300, dtype=torch.bool)
    R = random_rotation(1, generator=torch.Generator().manual_seed(2))[0]
    a = m(pts, val)
    b = m(pts @ R.T, val)
    close = ((a - b).abs().max(-1).values < 1e-3).float().mean()
    assert close > 0.95, float(close)
    # and a different cloud is described differently
    c = m(_box_surface(300, torch.Generator().manual_seed(3))[None] * 1.5, val)
    assert ((a - c).abs().max(-1).values > 1e-2).float().mean() > 0.5


def test_neighbours_normals_and_ppf():
    pts = torch.tensor([[[0.0, 0, 100], [1, 0, 100], [3, 0, 100], [0, 2, 100]]])
    val = torch.tensor([[True, True, True, False]])
    idx = nearest(pts, val, 3)
    assert idx[0, 0].tolist() == [0, 1, 2]  # the invalid point is never a neighbour
    assert dilated(idx, 2, 2)[0, 0].tolist() == [0, 2]
    plane = torch.cat([torch.rand(1, 50, 2) * 10, torch.full((1, 50, 1), 100.0)], -1)
    n = pca_normals(plane, nearest(plane, torch.ones(1, 50, dtype=torch.bool), 8))
    assert torch.allclose(n[..., 2], -torch.ones(1, 50), atol=1e-4)  # facing the camera
    f = edge_ppf(pts, torch.tensor([[[0.0, 0, -1]] * 4]), idx, torch.tensor([10.0]))
    assert torch.allclose(f[0, 0, 1], torch.tensor([0.1, 0.01, 0.0, 0.0, 1.0]))


def test_save_load_roundtrip(tmp_path):
    m = PointDescriptor({"d_in": 4, "width": 8, "d_app": 4, "d_out": 6}).eval()
    p = save_descriptor(m, tmp_path / "d.pt", meta={"step": 3})
    m2 = load_descriptor(p)
    pts = _box_surface(64, torch.Generator().manual_seed(0))[None]
    v, f = torch.ones(1, 64, dtype=torch.bool), torch.randn(1, 64, 4)
    assert torch.equal(m(pts, v, f), m2(pts, v, f))
    with pytest.raises(CheckpointError, match="no such file"):
        load_descriptor(tmp_path / "none.pt")
    torch.save({"x": 1}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="not a"):
        load_descriptor(tmp_path / "bad.pt")


def test_infonce_prefers_true_correspondences_and_gradcheck():
    gen = torch.Generator().manual_seed(0)
    pq = _box_surface(64, gen)[None]
    T = torch.eye(4)[None]
    T[0, :3, 3] = torch.tensor([5.0, 0, 0])
    pr = pq - T[0, :3, 3]  # the same surface in the reference camera
    v = torch.ones(1, 64, dtype=torch.bool)
    good = torch.nn.functional.normalize(torch.randn(1, 64, 16, generator=gen), dim=-1)
    bad = torch.nn.functional.normalize(torch.randn(1, 64, 16, generator=gen), dim=-1)
    lg, ig = infonce_loss(good, good, pq, pr, v, v, T, 0.01, 0.1)
    lb, ib = infonce_loss(good, bad, pq, pr, v, v, T, 0.01, 0.1)
    assert float(lg) < float(lb) and ig["nn_inlier"] == 1.0 and ib["nn_inlier"] < 0.5
    dq = good.double().clone().requires_grad_(True)
    torch.autograd.gradcheck(
        lambda x: infonce_loss(x, bad.double(), pq.double(), pr.double(), v, v, T.double(), 0.01, 0.1)[0], (dq,)
    )


def _toy_cache(n_obj: int = 2, views: int = 6, n: int = 128, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    pts, poses, obj, feats = [], [], [], []
    for o in range(n_obj):
        model = _box_surface(n, gen) - torch.tensor([0.0, 0.0, 500.0])
        desc = torch.randn(n, 8, generator=gen)
        for k in range(views):
            R = random_rotation(1, generator=gen)[0]
            t = torch.tensor([0.0, 0.0, 500.0])
            pts.append(model @ R.T + t)
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3], T[:3, 3] = R.double(), t.double()
            poses.append(T)
            obj.append(o)
            feats.append(desc + 0.01 * k)
    return {"points": torch.stack(pts), "valid": torch.ones(len(pts), n, dtype=torch.bool),
            "feats": torch.stack(feats).half(), "pose": torch.stack(poses), "obj_id": torch.tensor(obj),
            "name": [f"{i:06d}/0" for i in range(len(pts))]}  # fmt: skip


def test_feature_yardstick_scores_perfect_and_random_features():
    cache = _toy_cache()
    pairs = select_cache_pairs(cache, per_bin=4, seed=0)
    assert pairs == select_cache_pairs(cache, per_bin=4, seed=0) and len(pairs) > 0
    assert all(cache["obj_id"][q] == cache["obj_id"][r] for q, r, _ in pairs)
    perfect = feature_inlier_shares(lambda p, v, f: f, cache, pairs)  # the same descriptor at the same model point
    rand = feature_inlier_shares(lambda p, v, f: torch.randn(*p.shape[:2], 8), cache, pairs)
    shares = [v for k, v in perfect.items() if "/" not in k and not np.isnan(v)]
    assert shares and min(shares) == 1.0
    assert max(v for k, v in rand.items() if "/" not in k and not np.isnan(v)) < 0.5
    assert nn_matches(torch.eye(3), torch.eye(3)[[2, 0, 1]]).tolist() == [[0, 1], [1, 2], [2, 0]]
    with pytest.raises(InputError, match="per_bin"):
        select_cache_pairs(cache, per_bin=0)


def _write_cache(cache: dict, folder) -> None:
    import json

    folder.mkdir(parents=True)
    (folder / "cache_meta.json").write_text(json.dumps({"version": 1, "backbone": "toy", "n_store": 128}))
    torch.save({k: cache[k] for k in ("points", "valid", "feats", "pose", "obj_id", "name")}, folder / "shard-000000.pt")


def test_descriptor_training_checkpoints_and_resumes(tmp_path):
    import json

    from cogpose.train.descriptor import load_descriptor_config, train_descriptor

    _write_cache(_toy_cache(n_obj=3, views=5, seed=1), tmp_path / "train")
    _write_cache(_toy_cache(n_obj=2, views=5, seed=2), tmp_path / "val")
    over = [f"train_caches=[{tmp_path / 'train'}]", f"val_cache={tmp_path / 'val'}", "val_shards=", f"out={tmp_path / 'run'}",
            "steps=4", "batch_pairs=2", "n_points=64", "ckpt_every=2", "val_every=2", "log_every=1", "val_per_bin=2",
            "warmup=1", "model.d_in=8", "model.width=8", "model.d_app=8", "model.d_out=8"]  # fmt: skip
    cfg = load_descriptor_config(None, over)
    out = train_descriptor(cfg, progress=False)
    st = torch.load(out / "state.pt", weights_only=False)
    assert st["step"] == 4 and (out / "descriptor.pt").is_file()
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4]
    assert [r["step"] for r in rows if r["kind"] == "val"] == [2, 4]
    # resuming a finished run does nothing; a longer recipe continues from step 4
    train_descriptor(load_descriptor_config(None, [("steps=6" if o == "steps=4" else o) for o in over]), progress=False)
    assert torch.load(out / "state.pt", weights_only=False)["step"] == 6
    with pytest.raises(InputError, match="unknown key"):
        load_descriptor_config(None, ["model.nope=1"])


def test_skip_in_starts_from_the_input_feature():
    m = PointDescriptor({"d_in": 8, "width": 8, "d_app": 8, "d_out": 4, "skip_in": 1000.0}).eval()
    pts = _box_surface(64, torch.Generator().manual_seed(0))[None]
    f = torch.randn(1, 64, 8)
    out = m(pts, torch.ones(1, 64, dtype=torch.bool), f)
    assert out.shape == (1, 64, 12) and m.d_out == 12
    assert torch.allclose(out[..., :8], torch.nn.functional.normalize(f, dim=-1), atol=1e-5)
    with pytest.raises(InputError, match="skip_in"):
        PointDescriptor({"d_in": 0, "skip_in": 1.0})
