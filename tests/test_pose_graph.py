"""Label-free pose-graph targets (cogpose.train.pose_graph) and their use by CachedPairDataset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.train.pose_graph import (PoseGraphConfig, PoseGraphTargets, average_capture, build_pose_graph, captures,
                                      compose_captures, near_pairs)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _orbit(n: int, step: float = 12.0) -> np.ndarray:
    """Absolute poses of ``n`` frames of a camera path around an object (T_cam_obj, mm)."""
    return np.stack([_T(_rot([0.2, 1.0, 0.1], step * i), np.array([5.0 * i, -3.0, 600.0 + 2.0 * i])) for i in range(n)])


def _rot_err(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def test_captures_split_recordings_and_order_frames():
    names = ["000000_000017/0", "000000_000003/1", "000000_000001/1", "000000_000002/1", "000000_000016/0",
             "000000_000018/0", "000001_000100/0", "000000_000019/1"]
    obj = [7, 5, 5, 5, 7, 7, 7, 5]
    g = captures(names, obj, min_frames=2, frames_per_capture=16)
    # recording 0 (images 0-15) of object 5: images 1, 2, 3 in order; recording 1 of object 7: images 16-18;
    # image 19 of object 5 is recording 1 alone (1 frame), image 100 of shard 1 alone
    assert [list(x) for x in g] == [[2, 3, 1], [4, 0, 5]]
    assert len(captures(names, obj, min_frames=1, frames_per_capture=16)) == 4
    # without recordings: one capture per prefix and object (image 19 joins object 5's frames)
    assert [list(x) for x in captures(names, obj, min_frames=2)] == [[2, 3, 1, 7], [4, 0, 5]]
    with pytest.raises(InputError, match="PREFIX_IMAGE"):
        captures(["view-a"], [1])
    with pytest.raises(InputError, match="names"):
        captures(names, obj[:3])


def test_near_pairs_stay_inside_captures():
    e = near_pairs([np.array([4, 5, 6, 7]), np.array([0, 1])], 2)
    assert e.tolist() == [[4, 5], [4, 6], [5, 6], [5, 7], [6, 7], [0, 1]]
    with pytest.raises(InputError, match="max_gap"):
        near_pairs([np.array([0, 1])], 0)


def _edges(abs_T: np.ndarray, max_gap: int, rng: np.random.Generator, noise_deg: float = 1.0):
    n = len(abs_T)
    e = near_pairs([np.arange(n)], max_gap)
    T = []
    for a, b in e:
        rel = abs_T[b] @ np.linalg.inv(abs_T[a])
        R = _rot(rng.normal(size=3), rng.normal() * noise_deg) @ rel[:3, :3]
        T.append(_T(R, rel[:3, 3] + rng.normal(size=3)))
    return e, np.stack(T)


def test_average_capture_beats_the_chain_and_rejects_a_flip():
    """Noisy near edges: the averaged wide poses are closer than chaining consecutive edges; a flipped edge is
    weighted out (large residual) and does not spoil the others."""
    rng = np.random.default_rng(0)
    n = 14
    abs_T = _orbit(n)
    e, T = _edges(abs_T, 3, rng, noise_deg=1.5)
    bad = int(np.nonzero((e[:, 0] == 5) & (e[:, 1] == 6))[0][0])
    T[bad, :3, :3] = _rot([0, 0, 1], 180.0) @ T[bad, :3, :3]  # a flip
    Ta, res = average_capture(n, e, T, np.ones(len(e)), scale=200.0)
    assert res[bad, 0] > 90.0
    assert np.median(res[np.arange(len(e)) != bad, 0]) < 3.0
    gt_wide = abs_T[n - 1] @ np.linalg.inv(abs_T[0])
    avg_wide = Ta[n - 1] @ np.linalg.inv(Ta[0])
    assert _rot_err(avg_wide, gt_wide) < 3.0
    # chaining the consecutive edges crosses the flip
    chain = np.eye(4)
    for i in range(n - 1):
        chain = T[int(np.nonzero((e[:, 0] == i) & (e[:, 1] == i + 1))[0][0])] @ chain
    assert _rot_err(chain, gt_wide) > 90.0
    # no usable edge: no pose
    Tn, _ = average_capture(n, e, T, np.zeros(len(e)))
    assert np.isnan(Tn).all()


def test_compose_captures_targets_both_directions_and_support():
    rng = np.random.default_rng(1)
    abs_T = _orbit(8)
    e, T = _edges(abs_T, 2, rng, noise_deg=0.5)
    ok = np.ones(len(e), dtype=bool)
    ok[e[:, 0] == 7] = False  # frame 7 keeps only its two edges to 5 and 6 ...
    ok[(e[:, 0] == 6) & (e[:, 1] == 7)] = False  # ... then one: below min_support 2
    groups = [np.arange(8) + 10]
    out, inl = compose_captures(groups, e + 10, T, ok, cfg=PoseGraphConfig(min_support=2, tol_frac=0.05),
                                extent={i + 10: 200.0 for i in range(8)})
    d = out.as_dict()
    assert (17, 10) not in d and (10, 17) not in d  # frame 7 (view 17) has one supporting edge
    assert (16, 10) in d and (10, 16) in d
    np.testing.assert_allclose(d[(10, 16)] @ d[(16, 10)], np.eye(4), atol=1e-9)
    for (q, r), Tq in d.items():
        assert _rot_err(Tq, abs_T[q - 10] @ np.linalg.inv(abs_T[r - 10])) < 2.0
    assert inl[ok].all() and not inl[~ok].any()
    with pytest.raises(InputError, match="joins two captures"):
        compose_captures([np.arange(4), np.arange(4, 8)], np.array([[3, 4]]), T[:1], np.ones(1, bool))


class _StubPost:
    """The estimator's postprocessor for the build: a pose from the pair's points alone (centroid shift), the
    score from the point count; asserts that no pose reaches it."""

    def __init__(self, calls: list):
        self.calls = calls

    def from_network(self, out, batch):
        assert "T_q_r" not in batch and not bool(batch["has_gt"].any())
        self.calls.append(len(batch["q_points"]))
        B = len(batch["q_points"])
        # R_rq, t_rq: reference from query (the estimator's convention), here a pure translation
        t_rq = batch["r_points"].double().mean(1) - batch["q_points"].double().mean(1)
        return torch.eye(3, dtype=torch.float64).expand(B, 3, 3), t_rq, torch.full((B,), 0.9), None


class _StubEstimator:
    def __init__(self):
        self.calls: list = []
        self.postprocessor = _StubPost(self.calls)

    @property
    def model(self):
        return self

    def eval(self):
        return self

    def __call__(self, batch):
        return {}


def _cache(n_views: int = 12, n_pts: int = 64, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    poses = torch.eye(4).repeat(n_views, 1, 1)
    poses[:, :3, 3] = torch.randn(n_views, 3, generator=g) * 100
    return {"points": torch.randn(n_views, n_pts, 3, generator=g) * 50 + torch.arange(n_views)[:, None, None] * 10.0,
            "valid": torch.ones(n_views, n_pts, dtype=torch.bool), "feats": torch.randn(n_views, n_pts, 8, generator=g),
            "pose": poses, "obj_id": torch.tensor([1] * 6 + [2] * 6),
            "name": [f"000000_{i:06d}/0" for i in range(n_views)]}  # fmt: skip


def test_build_pose_graph_reads_no_pose_and_resumes(tmp_path):
    """The build is label-free (identical targets with every pose removed; the stub asserts that no batch carries
    one) and resumes from its journal without estimating a finished edge again; parts compose to the whole."""
    cfg = PoseGraphConfig(max_gap=2, n_fine=32, n_coarse=8, batch_size=4, min_support=2, frames_per_capture=6)
    data = _cache()
    blind = {**data, "pose": torch.full_like(data["pose"], float("nan"))}
    est = _StubEstimator()
    a = build_pose_graph(data, est, cfg, journal=tmp_path / "a.jsonl")
    n_edges = len(a.edges["pairs"])
    assert n_edges == 2 * (5 + 4) and sum(est.calls) == n_edges
    b = build_pose_graph(blind, _StubEstimator(), cfg)
    np.testing.assert_array_equal(a.pairs, b.pairs)
    np.testing.assert_allclose(a.T, b.T)
    assert len(a.pairs) == 2 * 6 * 5  # every frame supported: all ordered pairs of both captures
    again = _StubEstimator()
    c = build_pose_graph(data, again, cfg, journal=tmp_path / "a.jsonl")
    assert sum(again.calls) == 0
    np.testing.assert_allclose(a.T, c.T)
    # a build killed mid-write leaves a torn last line: the resume ignores it
    with open(tmp_path / "a.jsonl", "a") as fh:
        fh.write('{"k": 0, "a": 0, "b"')
    torn = _StubEstimator()
    np.testing.assert_allclose(build_pose_graph(data, torn, cfg, journal=tmp_path / "a.jsonl").T, a.T)
    assert sum(torn.calls) == 0
    # two parts, then the composition from their journals
    for i in range(2):
        assert build_pose_graph(data, _StubEstimator(), cfg, journal=tmp_path / f"p{i}.jsonl", part=(i, 2)) is None
    whole = _StubEstimator()
    d = build_pose_graph(data, whole, cfg, read=[tmp_path / "p0.jsonl", tmp_path / "p1.jsonl"])
    assert sum(whole.calls) == 0
    np.testing.assert_allclose(a.T, d.T)
    path = a.save(tmp_path / "t.pt")
    e = PoseGraphTargets.load(path)
    np.testing.assert_array_equal(e.pairs, a.pairs)
    assert e.names == data["name"] and e.config["max_gap"] == 2
    with pytest.raises(InputError, match="no file"):
        PoseGraphTargets.load(tmp_path / "none.pt")


def _targets(data: dict) -> PoseGraphTargets:
    """Exact targets between the first four views of object 1 (0-3) and views 6, 7 of object 2."""
    P = data["pose"].double().numpy()
    pairs = [(q, r) for grp in ((0, 1, 2, 3), (6, 7)) for q in grp for r in grp if q != r]
    T = np.stack([P[q] @ np.linalg.inv(P[r]) for q, r in pairs])
    return PoseGraphTargets(np.array(pairs), T, names=list(data["name"]))


def test_cached_pairs_with_targets_carry_them_and_read_no_pose(tmp_path):
    from cogpose.data.view_cache import CachedPairDataset

    data = _cache()
    P = data["pose"].clone()
    # rotations so that the targets fall in different bins: views 0-3 rotated 0 / 40 / 80 / 130 deg about z
    for i, deg in enumerate((0.0, 40.0, 80.0, 130.0)):
        P[i, :3, :3] = torch.from_numpy(_rot([0, 0, 1], deg)).float()
    data["pose"] = P
    t = _targets(data)
    path = t.save(tmp_path / "t.pt")
    blind = {**data, "pose": torch.full_like(P, float("nan"))}
    kw = dict(n_fine=32, n_coarse=8, pairs_per_epoch=24, ignore_poses=True)
    a = list(CachedPairDataset(data, targets=path, **kw))
    b = list(CachedPairDataset(blind, targets=path, **kw))
    target = t.as_dict()
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), k
        assert bool(x["has_gt"])
    # each sample's T_q_r is its pair's target (either direction): recover the pair from the points
    ds = CachedPairDataset(data, targets=t, **kw)
    seen = set()
    rng = np.random.default_rng(0)
    for _ in range(60):
        q, r = ds.draw(rng, 0)
        seen.add((q, r))
        s = ds.sample(q, r, torch.Generator().manual_seed(0))
        torch.testing.assert_close(s["T_q_r"].double(), torch.from_numpy(target[(q, r)]), atol=1e-4, rtol=0)
    assert seen <= set(target) and len(seen) > 6
    # bins by the targets' own rotation: only the 120-180 bin -> only pairs (0, 3) / (3, 0) of object 1
    wide = CachedPairDataset(data, targets=t, bin_weights=(0, 0, 0, 0, 1), **kw)
    assert {frozenset(wide.draw(rng, 0)) for _ in range(20)} == {frozenset((0, 3))}
    # (6, 7) 0 deg; (0, 1), (1, 2), (2, 3) 40-50; (0, 2) 80; (1, 3) 90; (0, 3) 130
    assert wide.pair_counts() == [1, 3, 1, 1, 1]
    with pytest.raises(InputError, match="ignore_poses"):
        CachedPairDataset(data, targets=t, n_fine=32, n_coarse=8)
    other = {**data, "name": [n.replace("000000", "000009") for n in data["name"]]}
    with pytest.raises(InputError, match="another view cache"):
        CachedPairDataset(other, targets=t, **kw)

