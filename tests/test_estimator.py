"""PoseEstimator / PoseResult / checkpoints on synthetic RGB-D views (an untrained tiny model)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from cogpose.data.views import RGBDView
from cogpose.errors import CheckpointError, InputError
from cogpose.estimator import (
    DEFAULT_CHECKPOINT,
    PoseEstimator,
    PostConfig,
    PoseResult,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)
from cogpose.geometry.transforms import rotation_error_deg
from cogpose.model import COG

pytestmark = pytest.mark.usefixtures("one_thread")


from tiny_model import TINY  # noqa: E402  (shared tiny conf)


def render_ellipsoid(R_obj: np.ndarray, t_obj: np.ndarray, H: int = 120, W: int = 160) -> RGBDView:
    """Ray-cast a textured ellipsoid (axes 60/40/30 mm) at pose (R_obj, t_obj) -> RGBDView (mm)."""
    K = np.array([[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]])
    axes = np.array([60.0, 40.0, 30.0])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    # ray x = s * d in camera frame -> object frame y = R^T (s d - t); solve |y / axes| = 1
    d_o = (rays @ R_obj) / axes
    o_o = (-R_obj.T @ t_obj) / axes
    a = (d_o**2).sum(-1)
    b = 2 * (d_o * o_o).sum(-1)
    c = (o_o**2).sum() - 1
    disc = b * b - 4 * a * c
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
    depth = np.where(hit, s, 0).astype(np.float32)  # z = s since d_z = 1
    y = (s[..., None] * d_o + o_o) * axes  # object coordinates
    rgb = np.stack(
        [128 + 100 * np.sin(y[..., 0] / 9), 128 + 100 * np.cos(y[..., 1] / 7), 128 + 100 * np.sin(y[..., 2] / 5)], -1
    )
    rgb = np.where(hit[..., None], rgb, 30).astype(np.uint8)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R_obj, t_obj
    return RGBDView(rgb=rgb, depth=depth, K=K, mask=hit, pose=pose, obj_id=1, name="synthetic")


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@pytest.fixture(scope="module")
def views():
    q = render_ellipsoid(rot("y", 20) @ rot("x", 10), np.array([5.0, -3.0, 400.0]))
    r = render_ellipsoid(rot("z", 35), np.array([-10.0, 4.0, 450.0]))
    return q, r


@pytest.fixture(scope="module")
def estimator():
    torch.manual_seed(0)
    return PoseEstimator(COG({**TINY, "feat_dim": 0}), n_fine=256, n_coarse=64)


def test_estimate_contract(estimator, views):
    q, r = views
    res = estimator.estimate(q, r)
    assert isinstance(res, PoseResult)
    assert res.R.shape == (3, 3) and res.t.shape == (3,) and res.R.dtype == np.float64
    assert np.allclose(res.R @ res.R.T, np.eye(3), atol=1e-5) and np.linalg.det(res.R) > 0
    assert res.T.shape == (4, 4) and np.allclose(res.T[:3, :3], res.R)
    assert 0.0 <= res.score <= 1.0
    n, m = res.points_query.shape[0], res.points_reference.shape[0]
    assert res.conf_query.shape == (n,) and res.conf_reference.shape == (m,)
    assert 0 < n <= 256 and np.all((res.conf_query >= 0) & (res.conf_query <= 1))
    for k in ("preprocess", "features", "coarse", "fine", "total"):
        assert k in res.timings and res.timings[k] >= 0
    ex = res.extra
    assert ex["matches"].shape[1] == 2 and ex["matches"][:, 0].max() < n and ex["matches"][:, 1].max() < m
    assert ex["match_scores"].shape == (ex["matches"].shape[0],)
    assert ex["uv_query"].shape == (n, 2) and ex["ent"] >= 1 and ex["delta_marginal"] >= 0
    assert 0 <= ex["mean_conf"] <= 1 and ex["R_coarse"].shape == (3, 3)
    # points are real masked depth points in the query camera: z inside the rendered depth range
    assert np.all(res.points_query[:, 2] > 300) and np.all(res.points_query[:, 2] < 500)


def test_deterministic_and_batch_equals_single(estimator, views):
    q, r = views
    a, b = estimator.estimate(q, r), estimator.estimate(q, r)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
    batch = estimator.estimate_batch([(q, r), (r, q), (q, r)], batch_size=2)
    assert len(batch) == 3
    assert np.allclose(batch[0].R, a.R, atol=1e-4) and np.allclose(batch[2].t, a.t, atol=1e-2)
    # the second pair of a batch draws its hypotheses as it would alone
    c = estimator.estimate(r, q)
    assert np.allclose(batch[1].R, c.R, atol=1e-4) and np.allclose(batch[1].t, c.t, atol=1e-2)
    assert batch[1].extra["hypothesis"] == c.extra["hypothesis"]


def test_batch_post_processing_in_threads_equals_one_after_another(estimator, views):
    q, r = views
    pairs = [(q, r), (r, q), (q, r), (r, q)]
    post = estimator.postprocessor.config
    try:
        estimator.postprocessor.config = dataclasses.replace(post, workers=1)
        seq = estimator.estimate_batch(pairs, batch_size=4)
        estimator.postprocessor.config = dataclasses.replace(post, workers=3)
        par = estimator.estimate_batch(pairs, batch_size=4)
    finally:
        estimator.postprocessor.config = post
    for a, b in zip(seq, par):
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.score == b.score
        assert a.extra["hypothesis"] == b.extra["hypothesis"]
    with pytest.raises(InputError, match="post.workers"):
        PostConfig(workers=-1)


def test_the_pipeline_gives_the_same_pose_on_the_gpu_search_path(monkeypatch, estimator, views):
    """Every neighbour search of the full pipeline (verification, ICP polish) on the brute-force path a GPU takes,
    run here on the CPU: the same pose and score as with the k-d trees."""
    from cogpose.geometry.icp import NearestNeighbours

    pytest.importorskip("scipy")
    q, r = views
    est = estimator
    a = est.estimate(q, r)
    monkeypatch.setattr(NearestNeighbours, "default_backend", "torch")
    b = est.estimate(q, r)
    assert a.extra["hypothesis"] == b.extra["hypothesis"]
    # the tree searches in float64, cdist in the clouds' float32: ICP ends a hair apart
    assert float(rotation_error_deg(a.R, b.R)) < 0.05 and np.allclose(a.t, b.t, atol=0.1)
    assert abs(a.score - b.score) < 1e-3


def test_input_errors(estimator, views):
    q, r = views
    empty = RGBDView(rgb=q.rgb, depth=q.depth, K=q.K, mask=np.zeros_like(q.mask), name="q_empty")
    with pytest.raises(InputError, match="mask"):
        estimator.estimate(empty, r)
    with pytest.raises(InputError):
        estimator.estimate("not a view", r)
    with pytest.raises(InputError):
        estimator.estimate_batch([(q, r)], batch_size=0)


def test_checkpoint_roundtrip(tmp_path, estimator, views):
    q, r = views
    path = save_checkpoint(tmp_path / "c.pt", estimator.model, backbone="none", meta={"note": "test"})
    ck = load_checkpoint(path)
    assert ck["format"] == "cogpose-checkpoint" and ck["backbone"] == "none" and ck["meta"]["note"] == "test"
    info = read_checkpoint_info(path)
    assert info["num_parameters"] == sum(p.numel() for p in estimator.model.parameters())
    est2 = PoseEstimator.from_pretrained(path, device="cpu", n_fine=256, n_coarse=64)
    a, b = estimator.estimate(q, r), est2.estimate(q, r)
    assert np.allclose(a.R, b.R, atol=1e-6) and np.allclose(a.t, b.t, atol=1e-4)
    # model-conf override through from_pretrained
    est3 = PoseEstimator.from_pretrained(path, device="cpu", n_fine=256, n_coarse=64, refine_iters=2)
    assert est3.estimate(q, r).extra["refine_iters"] == 2
    # one signature: no (model, path) order, no backbone dicts, no positional options
    with pytest.raises(InputError, match="model"):
        save_checkpoint(estimator.model, tmp_path / "d.pt")
    with pytest.raises(InputError, match="backbone"):
        save_checkpoint(tmp_path / "d.pt", estimator.model, backbone={"name": "none"})
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "d.pt", estimator.model, "none")
    assert load_checkpoint(save_checkpoint(tmp_path / "d.pt", estimator.model))["backbone"] == "none"


def test_checkpoint_errors(tmp_path, estimator):
    path = save_checkpoint(tmp_path / "c.pt", estimator.model, backbone="none")
    data = path.read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc"):
        load_checkpoint(trunc)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    obj = torch.load(path, weights_only=False)
    obj["cogpose_version"] = "9.9.0"
    old = tmp_path / "old.pt"
    torch.save(obj, old)
    import cogpose

    with pytest.raises(CheckpointError, match=r"9\.9\.0") as ei:
        load_checkpoint(old)
    assert cogpose.__version__ in str(ei.value)
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a cogpose-checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    # no temporary files are left behind by the atomic writer
    assert not list(tmp_path.glob("*.tmp"))


def test_from_pretrained_default():
    if DEFAULT_CHECKPOINT.is_file():
        est = PoseEstimator.from_pretrained(device="cpu")
        assert est.model.conf.feat_dim == est.backbone.dim
    else:
        with pytest.raises(CheckpointError, match="no shipped checkpoint"):
            PoseEstimator.from_pretrained()


def test_with_default_backbone(views):
    """The default offline backbone (xfeat_mnv2) plugs into the model (skips when its weights are missing)."""
    from cogpose.errors import DependencyError
    from cogpose.features import build_backbone

    try:
        bb = build_backbone("xfeat_mnv2")
    except DependencyError as exc:
        pytest.skip(str(exc))
    torch.manual_seed(0)
    est = PoseEstimator(COG({**TINY, "feat_dim": bb.dim}), bb, n_fine=256, n_coarse=64)
    res = est.estimate(*views)
    assert np.isfinite(res.R).all() and 0 <= res.score <= 1
    assert res.timings["features"] > 0


class _OracleCOG(COG):
    """A COG whose final pose is replaced by the GT query -> reference pose (the model's documented output
    convention), to check the estimator's conversion to the reference -> query result."""

    def forward(self, batch, refine_iters=None, timer=None, init=None):
        out = super().forward(batch, refine_iters=refine_iters, timer=timer, init=init)
        T = batch["T_q_r"].float()
        R_rq = T[:, :3, :3].transpose(-1, -2)
        out["R"], out["t"] = R_rq, -(R_rq @ T[:, :3, 3:]).squeeze(-1)
        return out


def test_result_direction_is_reference_to_query(views):
    q, r = views
    torch.manual_seed(0)
    est = PoseEstimator(_OracleCOG({**TINY, "feat_dim": 0}), n_fine=128, n_coarse=32, pipeline="paper")
    res = est.estimate(q, r)
    T_expected = q.pose @ np.linalg.inv(r.pose)  # x_q = T_q_r x_r
    assert np.allclose(res.T, T_expected, atol=1e-3)
    # the result maps reference points onto the query object surface: the GT object model frame agrees
    x_model = np.array([[10.0, 5.0, -3.0]])
    x_r = (r.pose[:3, :3] @ x_model.T).T + r.pose[:3, 3]
    x_q = (res.R @ x_r.T).T + res.t
    assert np.allclose(x_q, (q.pose[:3, :3] @ x_model.T).T + q.pose[:3, 3], atol=1e-2)


def test_padded_views_return_only_real_points(estimator):
    """A small view (fewer depth points than n_fine): padding never leaks into the result."""
    q = render_ellipsoid(rot("y", 20), np.array([0.0, 0.0, 1300.0]), H=60, W=80)
    r = render_ellipsoid(rot("x", 15), np.array([0.0, 0.0, 1350.0]), H=60, W=80)
    n_q = int((q.depth[q.mask] > 0).sum())
    assert n_q < 256  # the estimator samples 256 points: padding is needed
    res = estimator.estimate(q, r)
    assert res.points_query.shape[0] == n_q
    assert len(np.unique(res.points_query, axis=0)) == n_q  # no repeated (padding) points
    ex = res.extra
    assert ex["matches"][:, 0].max() < n_q and ex["matches"][:, 1].max() < res.points_reference.shape[0]


def test_pipelines_switches_and_identity_polish(views):
    """pipeline="paper" is the network's answer untouched; the full pipeline's polish recovers the identity
    for a view given as its own reference (< 0.5 mm, < 0.1 deg) and keeps a correct pose correct."""
    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    paper = PoseEstimator(model, n_fine=256, n_coarse=64, pipeline="paper")
    full = PoseEstimator(model, n_fine=256, n_coarse=64)
    a = paper.estimate(q, r)
    out = model.eval()({k: v[None] for k, v in paper.prepare(q, r).items() if torch.is_tensor(v)})
    R_rq = out["R"][0].detach().double().numpy()
    assert np.allclose(a.R, R_rq.T, atol=1e-3) and a.extra["pipeline"] == "paper" and "hypothesis" not in a.extra
    for est in (full, PoseEstimator(model, n_fine=256, n_coarse=64, post={"hypotheses": False, "verify": False})):
        res = est.estimate(q, q)
        assert np.linalg.norm(res.t) < 0.5, res.t
        assert np.degrees(np.arccos(np.clip((np.trace(res.R) - 1) / 2, -1, 1))) < 0.1
        assert res.extra["hypothesis"].endswith("+icp") and 0 <= res.score <= 1 and "post" in res.timings
    # a correct start stays correct through hypotheses (ellipsoid: geometry only), verification and polish
    oracle = PoseEstimator(_OracleCOG({**TINY, "feat_dim": 0}), n_fine=256, n_coarse=64,
                           post={"hypotheses": False})
    res = oracle.estimate(q, r)
    T_expected = q.pose @ np.linalg.inv(r.pose)
    assert np.degrees(np.arccos(np.clip((np.trace(res.R.T @ T_expected[:3, :3]) - 1) / 2, -1, 1))) < 1.0
    assert np.linalg.norm(res.t - T_expected[:3, 3]) < 3.0
    hyp = full.estimate(q, r)
    assert hyp.extra["n_hypotheses"] > 100
    with pytest.raises(InputError, match="pipeline"):
        PoseEstimator(model, pipeline="fast")
    with pytest.raises(InputError, match="post"):
        PoseEstimator(model, post={"polsh": False})


def test_shipped_checkpoints_load_by_name():
    from cogpose.estimator import resolve_checkpoint, shipped_checkpoints

    names = shipped_checkpoints()
    if "cog_default" not in names:
        pytest.skip("no shipped checkpoint in this installation")
    assert resolve_checkpoint("cog_default") == DEFAULT_CHECKPOINT
    est = PoseEstimator.from_pretrained(names[0], device="cpu")
    assert est.checkpoint.endswith(f"{names[0]}.pt")
    with pytest.raises(CheckpointError, match="shipped checkpoint name"):
        PoseEstimator.from_pretrained("no_such_model")


def test_unsupervised_checkpoint_is_shipped_label_free():
    """cog_unsupervised loads by name; its recorded recipe read no pose: the pairs and batches carry none
    (data.cache.ignore_poses), the pose terms read pseudo poses or pose-graph targets, and a warm start is itself
    such a checkpoint, back to random weights."""
    from cogpose.estimator import load_checkpoint, resolve_checkpoint, shipped_checkpoints

    if "cog_unsupervised" not in shipped_checkpoints():
        pytest.skip("no cog_unsupervised checkpoint in this installation")
    path = resolve_checkpoint("cog_unsupervised")
    meta = load_checkpoint(path)["meta"]
    root = Path(__file__).resolve().parents[1]
    chain = 0
    while True:
        cache = meta["data"]["cache"]
        assert cache["ignore_poses"]  # no pose chooses a pair or reaches a batch
        assert meta["train"]["pseudo_pose"]["enabled"] or cache.get("pose_graph")
        assert meta["loss"]["gamma_match"] > 0 and meta["loss"]["conf_label"] == "gt_overlap"
        init = meta["train"].get("init_from")
        if not init:
            break
        if not (root / init).is_file():
            pytest.skip(f"the warm start {init} is in a source checkout only")
        meta = load_checkpoint(root / init)["meta"]
        chain += 1
        assert chain < 5
    est = PoseEstimator.from_pretrained("cog_unsupervised", device="cpu")
    top = load_checkpoint(path)["meta"]
    assert est.checkpoint.endswith("cog_unsupervised.pt")
    assert est.n_fine == (top.get("inference") or {}).get("n_fine", top["n_fine"])


def test_appearance_term_selects_backbone_parts():
    """post.appearance names one backbone part, several joined by '+', 'all' or 'none'."""

    class _Parts(torch.nn.Module):
        dim = 10
        parts = [("a", 4), ("b", 2), ("c", 4)]

    model = COG({**TINY, "feat_dim": 10})

    def cols(name):
        est = PoseEstimator(model, backbone=_Parts(), post={"appearance": name})
        sl = est.postprocessor.appearance
        return None if sl is None else torch.arange(10)[sl].tolist()

    assert cols("b") == [4, 5] and cols("all") == list(range(10)) and cols("none") is None
    assert cols("a+c") == [0, 1, 2, 3, 6, 7, 8, 9]
    assert cols("nope") == list(range(10))  # a backbone without that part: all of its features


def test_geometric_hypotheses_and_refined_winner(views):
    """post.geo_hypotheses / post.grid_hypotheses add that many hypotheses to the pool; post.refine_winner only
    ever replaces the winner by a pose that scores higher (same pair, same seed)."""
    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    base = {"geo_hypotheses": 0, "refine_winner": False, "early_exit": 0.0}  # one stage: every option runs
    a = PoseEstimator(model, n_fine=256, n_coarse=64, post=base).estimate(q, r)
    b = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "geo_hypotheses": 48}).estimate(q, r)
    assert b.extra["n_hypotheses"] == a.extra["n_hypotheses"] + 48
    g = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "grid_hypotheses": 16}).estimate(q, r)
    assert g.extra["n_hypotheses"] == a.extra["n_hypotheses"] + 16
    c = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "refine_winner": True}).estimate(q, r)
    assert c.score >= a.score - 1e-6
    if c.score > a.score:
        assert ">" in c.extra["hypothesis"]  # "<first winner>><refine pass winner>"
    else:
        assert np.allclose(c.T, a.T) and c.extra["hypothesis"] == a.extra["hypothesis"]


def test_staged_search_ends_early_or_gives_the_one_stage_answer(views):
    """post.early_exit: above 1 both stages always run (the first only recorded) and the answer is the one-stage
    answer; at a threshold every winner passes, the FPFH hypotheses and the second fine pass are skipped."""
    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    base = {"geo_hypotheses": 48, "refine_winner": True}
    one = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "early_exit": 0.0}).estimate(q, r)
    rec = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "early_exit": 2.0}).estimate(q, r)
    assert "plan_stage" not in one.extra
    np.testing.assert_allclose(rec.T, one.T, atol=1e-9)
    assert rec.score == pytest.approx(one.score) and rec.extra["n_hypotheses"] == one.extra["n_hypotheses"]
    stage = rec.extra["plan_stage"]
    assert stage["exit"] is False and stage["score"] <= rec.score + 1e-6 and stage["T"].shape == (4, 4)
    early = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "early_exit": 1e-6}).estimate(q, r)
    assert early.extra["plan_stage"]["exit"] is True
    assert early.extra["n_hypotheses"] == one.extra["n_hypotheses"] - 48  # no FPFH hypotheses
    assert ">" not in early.extra["hypothesis"]  # no second fine pass
    np.testing.assert_allclose(early.T, early.extra["plan_stage"]["T"], atol=1e-9)
    assert early.score == pytest.approx(early.extra["plan_stage"]["score"])


def test_staged_search_scores_each_candidate_once(views, monkeypatch):
    """The second stage reuses the first stage's scores (its candidates are the first stage's and the FPFH
    hypotheses): running both stages scores hardly more hypotheses than one stage does - not the plans' hundreds
    again - and returns the same pose and alternatives."""
    import cogpose.matching.hypotheses as hyp

    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    real, rows = hyp.score_hypotheses, []

    def counting(R, *args, **kwargs):
        rows.append(int(R.shape[0]))
        return real(R, *args, **kwargs)

    monkeypatch.setattr(hyp, "score_hypotheses", counting)
    base = {"geo_hypotheses": 48, "refine_winner": True}
    one = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "early_exit": 0.0}).estimate(q, r)
    n_one, rows[:] = sum(rows), []
    both = PoseEstimator(model, n_fine=256, n_coarse=64, post={**base, "early_exit": 2.0}).estimate(q, r)
    n_first = one.extra["n_hypotheses"] - 48  # the first stage's candidates
    assert sum(rows) - n_one <= 16 + 3 + 2 < n_first, (sum(rows), n_one, n_first)  # its fine scores and polish at most
    np.testing.assert_array_equal(both.T, one.T)
    assert [a["score"] for a in both.alternatives] == [a["score"] for a in one.alternatives]


class _OffOracleCOG(COG):
    """A COG whose final pose is the GT query -> reference pose turned by 10 deg about the x axis through the
    query cloud's centroid."""

    def forward(self, batch, refine_iters=None, timer=None, init=None):
        out = super().forward(batch, refine_iters=refine_iters, timer=timer, init=init)
        T = batch["T_q_r"].float()
        R_rq = T[:, :3, :3].transpose(-1, -2)
        t_rq = -(R_rq @ T[:, :3, 3:]).squeeze(-1)
        v = batch["q_valid"].float()[..., None]
        c = (batch["q_points"].float() * v).sum(1) / v.sum(1)  # [B, 3]
        dR = torch.as_tensor(rot("x", 10.0), dtype=torch.float32)
        # x_r = R_rq (dR (x_q - c) + c) + t_rq
        out["R"] = R_rq @ dR
        out["t"] = t_rq + (R_rq @ (c - c @ dR.T)[..., None]).squeeze(-1)
        return out


@pytest.mark.parametrize("check", [False, True])
def test_polish_taken_when_the_dense_clouds_prefer_it(views, monkeypatch, check):
    """post.polish_dense_check: when the score on the fine points prefers the unpolished winner (here made so by
    halving the score of near-GT poses on the fine points, as the winner's selection bias does), the ICP polish
    is still taken if it fits the dense clouds better; without the check the 10 deg-off winner stays."""
    import cogpose.matching.hypotheses as H

    q, r = views
    R_gt_rq = (q.pose @ np.linalg.inv(r.pose))[:3, :3].T
    real = H.score_hypotheses

    def biased(R, t, P, Q, *args, **kwargs):
        s = real(R, t, P, Q, *args, **kwargs)
        if P.shape[0] > 256:  # the dense clouds (1024 points): unbiased
            return s
        near = rotation_error_deg(torch.as_tensor(R_gt_rq).expand(len(R), 3, 3), R.double().cpu()) < 3.0
        return torch.where(near.to(s.device), 0.5 * s, s)

    monkeypatch.setattr(H, "score_hypotheses", biased)
    torch.manual_seed(0)
    post = {"hypotheses": False, "geo_hypotheses": 0, "refine_winner": False, "polish_dense_check": check}
    est = PoseEstimator(_OffOracleCOG({**TINY, "feat_dim": 0}), n_fine=256, n_coarse=64, post=post)
    res = est.estimate(q, r)
    err = float(rotation_error_deg(res.R, (q.pose @ np.linalg.inv(r.pose))[:3, :3]))
    if check:
        assert err < 2.0 and res.extra["hypothesis"].endswith("+icp"), (err, res.extra)
    else:
        assert abs(err - 10.0) < 1.0 and "+icp" not in res.extra["hypothesis"], (err, res.extra)


def _bumpy_surface(n: int, seed: int) -> torch.Tensor:
    """``[n, 3]`` points (mm) on a closed star-shaped surface with no symmetry, 500 mm in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    x, y, z = d.unbind(-1)
    r = 60 * (1 + 0.35 * x * y + 0.25 * torch.relu(z) ** 2 + 0.2 * x + 0.15 * y * z * z)
    return d * r[:, None] + torch.tensor([0.0, 0.0, 500.0], dtype=torch.float64)


def test_grid_hypotheses_reach_a_far_rotation():
    """post.grid_hypotheses: rotations spread over SO(3), each ICP-aligned from the centroids, so one of them lands
    on a pose 150 deg from the identity that no local method reaches from there."""
    P = _bumpy_surface(1024, 0)
    R_gt = torch.as_tensor(rot("x", 150.0) @ rot("z", 40.0))
    c = P.mean(0)
    Q = (_bumpy_surface(1024, 1) - c) @ R_gt.T + c + torch.tensor([20.0, -10.0, 30.0], dtype=torch.float64)
    batch = {"q_dense": P[None].float(), "q_dense_valid": torch.ones(1, 1024, dtype=torch.bool),
             "r_dense": Q[None].float(), "r_dense_valid": torch.ones(1, 1024, dtype=torch.bool)}  # fmt: skip
    size = torch.tensor(240.0)
    from cogpose.inference.post import PairCache
    from cogpose.matching.hypotheses import grid_hypotheses

    dq, dqv = batch["r_dense"], batch["r_dense_valid"]
    normals = PairCache(batch, 0).normals("r")
    Rh, th = grid_hypotheses(P.float(), batch["q_dense_valid"][0], dq, dqv, normals, size, 128)
    assert Rh.shape == (128, 3, 3) and th.shape == (128, 3)
    err = rotation_error_deg(R_gt.expand(128, 3, 3), Rh.double())
    assert float(err.min()) < 3.0, float(err.min())
    one, _ = grid_hypotheses(P.float(), batch["q_dense_valid"][0], dq, dqv, normals, size, 1)  # a local method
    assert float(rotation_error_deg(R_gt, one[0].double())) > 30.0


def test_post_config_is_frozen_typed_and_has_the_paper_preset():
    import dataclasses

    from cogpose.estimator import DEFAULT_POST
    from cogpose.inference.post import PostConfig

    c = PostConfig()
    assert dict(DEFAULT_POST) == c.to_dict() and c.active and c.needs_dense
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.tau = 0.1  # type: ignore[misc]
    p = PostConfig.paper()
    assert not p.active and not p.needs_dense and p.n_hypotheses == c.n_hypotheses
    o = PostConfig.from_overrides({"n_hypotheses": 64.0, "polish": 0, "tau": 1})
    assert o.n_hypotheses == 64 and type(o.n_hypotheses) is int and o.polish is False and type(o.tau) is float
    with pytest.raises(InputError, match="post.verify"):
        PostConfig(verify="no")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="unknown option"):
        PostConfig.from_overrides({"polsh": False})
    # the paper pipeline runs none of the steps whatever the overrides say
    model = COG({**TINY, "feat_dim": 0})
    assert not PoseEstimator(model, pipeline="paper", post={"polish": True}).post.active


def test_post_processor_entry_points_check_their_pass(views):
    """from_network needs a pass with a coarse phase, from_pose a pass from a given pose; the refine() path
    (from_pose) scores the two candidates it names."""
    q, r = views
    torch.manual_seed(0)
    est = PoseEstimator(COG({**TINY, "feat_dim": 0}), n_fine=256, n_coarse=64)
    batch = {k: v[None] for k, v in est.prepare(q, r).items() if torch.is_tensor(v)}
    with torch.no_grad():
        out = est.model(batch)
    with pytest.raises(InputError, match="from_pose"):
        est.postprocessor.from_network({**out, "coarse": None}, batch)
    with pytest.raises(InputError, match="given pose"):
        est.postprocessor.from_pose(out, batch)
    chosen = est.postprocessor.from_network(out, batch)
    assert chosen.R.shape == (1, 3, 3) and chosen.info[0]["n_hypotheses"] > 2 and 0 <= float(chosen.score[0]) <= 1
    res = est.refine(q, r, est.estimate(q, r).T)
    assert res.extra["start"] == "init" and res.extra["n_hypotheses"] == 2
    assert res.extra["hypothesis"].split("+")[0] in ("network", "init")


def test_historical_checkpoints_load_by_name_from_a_checkout():
    """The wheel ships cog_default and cog_unsupervised only; a checkout keeps the warm starts of the training
    recipes in checkpoints/, loadable by name."""
    from cogpose.inference.checkpoint import CHECKOUT_CHECKPOINTS, resolve_checkpoint

    shipped = sorted(p.name for p in DEFAULT_CHECKPOINT.parent.glob("*.pt"))
    if shipped:
        assert shipped == ["cog_default.pt", "cog_unsupervised.pt"]
    if not CHECKOUT_CHECKPOINTS.is_dir():
        pytest.skip("not a source checkout")
    for name in ("cog_ship45", "cog_wide5060", "cog_cont3047"):
        path = resolve_checkpoint(name)
        assert path == CHECKOUT_CHECKPOINTS / f"{name}.pt"
        assert load_checkpoint(path)["backbone"] == "xfeat_mnv2"
    # the network trained on the novel views' inputs runs with them by default
    est = PoseEstimator.from_pretrained("cog_novel")
    assert est.novel is not None and not est.novel.refine and (est.n_fine, est.n_coarse) == (1024, 256)
    assert PoseEstimator.from_pretrained("cog_novel", novel_views=False).novel is None
    # ... and the one trained on the trained backbone's novel views carries that backbone's weights
    tuned = PoseEstimator.from_pretrained("cog_novel_tuned")
    assert tuned.novel is not None and tuned.backbone.weight_files["finetuned"].endswith("(embedded)")


def test_alternatives_are_distinct_poses_best_first(views):
    """``PoseResult.alternatives``: the returned pose first, then verified candidates at least ``alt_min_deg``
    apart from every pose before them; none with the paper pipeline; the estimate command's JSON carries them."""
    from cogpose.commands.pose_io import alternatives_json
    from cogpose.geometry.transforms import rotation_angle_deg

    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    res = PoseEstimator(model, n_fine=256, n_coarse=64).estimate(q, r)
    alts = res.alternatives
    assert 2 <= len(alts) <= 4, len(alts)
    assert np.allclose(alts[0]["T"], res.T) and alts[0]["score"] == pytest.approx(res.score)
    Rs = torch.as_tensor(np.stack([a["T"][:3, :3] for a in alts]))
    gaps = rotation_angle_deg(Rs[:, None].transpose(-1, -2) @ Rs[None])
    off = ~torch.eye(len(alts), dtype=torch.bool)
    assert bool((gaps[off] >= 30.0 - 1e-6).all()), gaps
    assert all(np.isfinite(a["score"]) and a["source"] for a in alts)
    js = alternatives_json(res)
    assert js[0]["rotation_from_returned_deg"] == pytest.approx(0.0, abs=1e-6) and len(js) == len(alts)
    two = PoseEstimator(model, n_fine=256, n_coarse=64, post={"n_alternatives": 2}).estimate(q, r)
    assert len(two.alternatives) <= 2
    assert PoseEstimator(model, n_fine=256, n_coarse=64, pipeline="paper").estimate(q, r).alternatives == []


def test_sampler_option_is_checked_and_used(views):
    """post.sampler: "inverse_cdf" draws other minimal sets (the same law), anything else is refused."""
    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    with pytest.raises(InputError, match="post.sampler"):
        PoseEstimator(model, n_fine=256, n_coarse=64, post={"sampler": "gumbel"})
    a = PoseEstimator(model, n_fine=256, n_coarse=64, post={"sampler": "inverse_cdf"}).estimate(q, r)
    assert np.isfinite(a.T).all() and 0.0 <= a.score <= 1.0


def test_first_pass_on_a_prefix_of_the_coarse_points(views):
    """post.first_points: the verification's first pass on the first K coarse points (FPS order); K at least the
    coarse count is the full pass exactly, a small K still gives a verified answer; a negative K is refused."""
    q, r = views
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0})
    full = PoseEstimator(model, n_fine=256, n_coarse=64, post={"first_points": 0}).estimate(q, r)
    same = PoseEstimator(model, n_fine=256, n_coarse=64, post={"first_points": 64}).estimate(q, r)
    assert np.array_equal(full.T, same.T) and full.score == same.score
    part = PoseEstimator(model, n_fine=256, n_coarse=64, post={"first_points": 16}).estimate(q, r)
    assert np.isfinite(part.T).all() and 0.0 <= part.score <= 1.0
    with pytest.raises(InputError, match="post.first_points"):
        PoseEstimator(model, n_fine=256, n_coarse=64, post={"first_points": -1})


@pytest.mark.parametrize("compete,alternatives", [(False, {}), (True, {}), (True, {"n_alternatives": 1}),
                                                  (True, {"turned_copies": False})])
def test_a_turned_copy_that_scores_higher_wins_with_turned_compete(views, monkeypatch, compete, alternatives):
    """post.turned_compete: the winner's half turns (PostProcessor.turned_copies, made for the alternatives) replace
    it when one scores higher, also with the alternatives off (then made for this alone); without the option they
    stay alternatives."""
    from cogpose.inference.post import PostProcessor

    q, r = views
    R_gt_rq = torch.as_tensor((q.pose @ np.linalg.inv(r.pose))[:3, :3].T, dtype=torch.float32)
    T_gt_rq = np.linalg.inv(q.pose @ np.linalg.inv(r.pose))
    t_gt_rq = torch.as_tensor(T_gt_rq[:3, 3], dtype=torch.float32)

    def copies(self, R, t, *args, **kwargs):  # one "copy": the GT pose, scored above anything else
        return R_gt_rq[None].to(R), t_gt_rq[None].to(t), torch.tensor([2.0]).to(R), ["turned"]

    monkeypatch.setattr(PostProcessor, "turned_copies", copies)
    torch.manual_seed(0)
    post = {"hypotheses": False, "geo_hypotheses": 0, "refine_winner": False, "polish": False,
            "turned_compete": compete, **alternatives}  # fmt: skip
    res = PoseEstimator(_OffOracleCOG({**TINY, "feat_dim": 0}), n_fine=256, n_coarse=64, post=post).estimate(q, r)
    err = float(rotation_error_deg(res.R, (q.pose @ np.linalg.inv(r.pose))[:3, :3]))
    if compete:
        assert err < 1e-3 and res.extra["hypothesis"].endswith(">turned"), (err, res.extra)
    else:
        assert abs(err - 10.0) < 1.0 and "turned" not in res.extra["hypothesis"]  # (10 deg away: no alternative)


def test_hue_embedding_and_the_verification_hue_term():
    """post.hue_weight: the points' hues join the verification's appearance term. The embedding's dot product is ~1
    for one hue at two brightnesses and ~0 across hues; two poses that fit a shape-symmetric cloud alike are told
    apart by the hues only when they are in the appearance term."""
    from cogpose.inference.post import hue_embedding
    from cogpose.matching.hypotheses import score_hypotheses

    c = torch.tensor([[200.0, 50, 50], [150, 38, 38], [50, 200, 50], [40, 60, 200]]).repeat(8, 1)
    e = hue_embedding(c)
    assert e.shape == (32, 100) and torch.allclose(e.norm(dim=-1), torch.ones(32))
    sim = e[:4] @ e[:4].T
    assert sim[0, 1] > 0.9 and sim[0, 2] < 0.05 and sim[2, 3] < 0.05
    g = torch.Generator().manual_seed(0)
    half = torch.rand(150, 3, generator=g) * torch.tensor([50.0, 60.0, 40.0]) - torch.tensor([0.0, 30.0, 20.0])
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))  # the cloud's half turn: the same shape, the halves swapped
    P = torch.cat([half, half @ flip.T])
    colours = torch.where((P[:, :1] > 0), torch.tensor([200.0, 40, 40]), torch.tensor([40.0, 40, 200]))  # two halves
    R, t = torch.stack([torch.eye(3), flip]), torch.zeros(2, 3)
    ones, tau = torch.ones(len(P)), torch.tensor(4.0)
    F = torch.nn.functional.normalize(torch.ones(len(P), 8), dim=-1)  # features that cannot tell the halves apart
    plain = score_hypotheses(R, t, P, P, ones, ones, F, F, tau)
    w = 0.5
    H = torch.cat([(1 - w) ** 0.5 * F, w**0.5 * hue_embedding(colours)], -1)
    hued = score_hypotheses(R, t, P, P, ones, ones, H, H, tau)
    assert abs(float(plain[0] - plain[1])) < 0.05
    assert float(hued[0] - hued[1]) > 0.3


def test_hue_term_runs_in_the_estimator(views):
    """The estimator with post.hue_weight > 0 returns a valid pose with its appearance term widened by the hues."""
    q, r = views
    torch.manual_seed(0)

    class _Feats(torch.nn.Module):
        dim = 8
        parts = [("a", 8)]

        def forward(self, images, uv):  # [B, N, 8]: constant features (the hues do the work)
            return torch.ones(uv.shape[0], uv.shape[1], 8)

    model = COG({**TINY, "feat_dim": 8})
    res = PoseEstimator(model, backbone=_Feats(), n_fine=256, n_coarse=64, post={"hue_weight": 0.5}).estimate(q, r)
    assert np.isfinite(res.R).all() and np.isfinite(res.t).all() and 0.0 <= res.score <= 1.0
    plain = PoseEstimator(model, backbone=_Feats(), n_fine=256, n_coarse=64).estimate(q, r)
    assert abs(res.score - plain.score) > 1e-3  # the hues entered the score (constant features alone give 1)
    from cogpose.errors import InputError
    from cogpose.inference.post import PostConfig

    with pytest.raises(InputError, match="hue_weight"):
        PostConfig(hue_weight=1.5)
    with pytest.raises(InputError, match="hue_width"):
        PostConfig(hue_width=0.0)
