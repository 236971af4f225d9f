"""Novel views of the reference (cogpose.features.novel_view): the splat renders where the camera says, culls back
faces, and the search finds the rendering a query was taken from."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.features.novel_view import (NovelViews, NovelViewSearch, depth_normals, masked_crop_features,
                                         splat_points, viewpoint_rotations)
from patch_backbone import PatchBackbone

K = np.array([[200.0, 0.0, 63.5], [0.0, 200.0, 47.5], [0.0, 0.0, 1.0]])
H, W = 96, 128


def _plane_view(seed: int = 0, tilt_deg: float = 20.0) -> SimpleNamespace:
    """A randomly textured plane, 600 mm away, tilted about the camera's x axis, masked to a disc."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    t = math.radians(tilt_deg)
    n = np.array([0.0, math.sin(t), -math.cos(t)])  # plane n . x = -600 cos(t), facing the camera
    z = (-600.0 * math.cos(t)) / (n[0] * rx + n[1] * ry + n[2])
    mask = (u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2 < 40.0**2
    tex = rng.integers(0, 256, (H // 4 + 1, W // 4 + 1, 3), dtype=np.uint8)
    rgb = np.repeat(np.repeat(tex, 4, 0), 4, 1)[:H, :W]  # 4-pixel texels: a texture a patch can tell apart
    return SimpleNamespace(rgb=np.ascontiguousarray(rgb), depth=np.where(mask, z, 0.0).astype(np.float32), K=K, mask=mask)


def _points(view: SimpleNamespace, n: int = 300, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    from cogpose.geometry.pointcloud import backproject

    pts, uv = backproject(view.depth, view.K, view.mask)
    idx = np.random.default_rng(seed).choice(len(pts), n, replace=False)
    return torch.from_numpy(pts[idx]), torch.from_numpy(uv[idx]).float()


def _seen_from(ref: SimpleNamespace, P: torch.Tensor, Rv: torch.Tensor):
    """The query: ``ref`` rendered with the object turned by ``Rv`` about the centroid of ``P``; its view, the
    points ``P`` moved there ``[M, 3]`` and their pixels ``[M, 2]``."""
    c = P.double().mean(0)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = Rv, c - Rv @ c
    rgb, depth, m = splat_points(*NovelViewSearch.cloud(ref), T, torch.from_numpy(K), (H, W))
    query = SimpleNamespace(rgb=rgb.numpy(), depth=np.where(m.numpy(), depth.numpy(), 0.0), K=K, mask=m.numpy())
    X = (P.double() @ Rv.T + T[:3, 3]).float()
    return query, X, torch.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], -1)


def test_depth_normals_of_a_plane_face_the_camera():
    view = _plane_view(tilt_deg=30.0)
    n = depth_normals(view.depth, view.K)
    inner = view.mask.copy()
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    inner &= np.roll(view.mask, 1, 0) & np.roll(view.mask, -1, 0) & np.roll(view.mask, 1, 1) & np.roll(view.mask, -1, 1)
    want = torch.tensor([0.0, math.sin(math.radians(30.0)), -math.cos(math.radians(30.0))])
    got = n[torch.from_numpy(inner)]
    assert torch.allclose(got, want.expand_as(got), atol=1e-3)
    assert float(n[~torch.from_numpy(view.mask)].abs().sum()) == 0.0  # no depth, no normal


def test_the_identity_splat_reproduces_the_view():
    view = _plane_view()
    cloud = NovelViewSearch.cloud(view)
    rgb, depth, m = splat_points(*cloud, torch.eye(4), torch.from_numpy(K), (H, W))
    mask = torch.from_numpy(view.mask)
    assert bool(m[mask].all())
    # each pixel's own splat is nearest at its own pixel (the 2 x 2 footprint's other points lie behind or tie)
    same = (rgb[mask] == torch.from_numpy(view.rgb)[mask]).all(-1).float().mean()
    assert float(same) > 0.5
    assert torch.allclose(depth[mask], torch.from_numpy(view.depth)[mask], rtol=0.02)
    assert bool(torch.isinf(depth[~m]).all()) and int(rgb[~m].sum()) == 0


def test_a_splat_lands_where_the_camera_projects_it_and_back_faces_are_culled():
    p = torch.tensor([[10.0, -5.0, 500.0]])
    col = torch.tensor([[200, 100, 50]], dtype=torch.uint8)
    facing = torch.tensor([[0.0, 0.0, -1.0]])
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([4.0, 2.0, 0.0])
    rgb, depth, m = splat_points(p, col, facing, T, torch.from_numpy(K), (H, W), close=0)
    u, v = 200 * 14.0 / 500 + 63.5, 200 * -3.0 / 500 + 47.5
    ys, xs = torch.nonzero(m, as_tuple=True)
    assert set(xs.tolist()) == {math.floor(u), math.floor(u) + 1} and set(ys.tolist()) == {math.floor(v), math.floor(v) + 1}
    assert float(depth[ys[0], xs[0]]) == pytest.approx(500.0) and rgb[ys[0], xs[0]].tolist() == [200, 100, 50]
    away = torch.tensor([[0.0, 0.0, 1.0]])  # its normal faces away from the camera: the back of a surface
    assert not bool(splat_points(p, col, away, T, torch.from_numpy(K), (H, W))[2].any())
    with pytest.raises(InputError, match="splat_points"):
        splat_points(p, col[:, :2], facing, T, torch.from_numpy(K), (H, W))


def test_the_windowed_splat_is_the_whole_frames():
    """splat_points renders the splats' bounding box only (window=True, the default) and gives the very image,
    depth and mask of the whole frame, also for clouds cut by the frame's border, for points with unknown normals
    (kept) and for clouds that miss the frame."""
    g = torch.Generator().manual_seed(0)
    Kt = torch.tensor([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]], dtype=torch.float64)
    for centre in ([0.0, 0.0, 800.0], [-420.0, 10.0, 800.0], [250.0, 300.0, 800.0], [2000.0, 0.0, 800.0]):
        P = torch.tensor(centre, dtype=torch.float64) + torch.randn(1500, 3, generator=g, dtype=torch.float64) * torch.tensor(
            [40.0, 30.0, 20.0], dtype=torch.float64)  # fmt: skip
        col = torch.randint(0, 256, (1500, 3), generator=g, dtype=torch.uint8)
        nrm = torch.nn.functional.normalize(torch.randn(1500, 3, generator=g, dtype=torch.float64), dim=-1)
        nrm[:150] = 0
        T = torch.eye(4, dtype=torch.float64)
        fast = splat_points(P, col, nrm, T, Kt, (480, 640))
        full = splat_points(P, col, nrm, T, Kt, (480, 640), window=False)
        assert all(torch.equal(a, b) for a, b in zip(fast, full)), centre
        assert fast[0].shape == (480, 640, 3) and fast[2].dtype == torch.bool
    assert not bool(fast[2].any())  # the last cloud lies outside the frame


def test_the_viewpoint_grid():
    R = viewpoint_rotations((40.0, 80.0), azimuths=6)
    assert R.shape == (13, 3, 3) and torch.equal(R[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(13, 3, 3), atol=1e-12)
    angles = torch.rad2deg(torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert torch.allclose(angles[1:7], torch.full((6,), 40.0, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(angles[7:], torch.full((6,), 80.0, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(R[1:, 2, 2], torch.cos(torch.deg2rad(angles[1:])), atol=1e-9)  # axes in the image plane
    with pytest.raises(InputError, match="tilts"):
        viewpoint_rotations((200.0,))
    with pytest.raises(InputError, match="rolls"):
        NovelViewSearch(rolls=3)


def test_the_search_finds_the_rendering_the_query_was_taken_from():
    bb = PatchBackbone()
    ref = _plane_view(seed=3)
    P, uv = _points(ref)
    search = NovelViewSearch(tilts=(30.0,), azimuths=4, rolls=4, iters=100, prefilter=0, prefilter_ref_points=256)
    nv = search.describe_reference(bb, ref, P, uv)
    C = 4 * (1 + 4)
    assert nv.feats.shape == (C, 300, 75) and nv.visible.shape == (C, 300) and bool(nv.visible[0].all())
    assert torch.allclose(nv.unit.norm(dim=-1), torch.ones(C, 300), atol=1e-5)
    assert torch.equal(nv.feats[0], masked_crop_features(bb, ref.rgb, ref.mask, uv)[0])
    # the prefilter's sample of 256 of the 300 points, made once with the views (none by default: all points)
    assert NovelViewSearch().describe_reference(bb, ref, P, uv).sample is None
    assert nv.sample is not None and nv.sample_unit.shape == (C, 256, 75) and nv.sample_unit.is_contiguous()
    assert torch.equal(nv.sample_unit, nv.unit[:, nv.sample]) and torch.equal(nv.sample_visible, nv.visible[:, nv.sample])
    # the query: the reference seen from the grid's third viewpoint (turned 30 deg about the image's y axis)
    Rv = viewpoint_rotations((30.0,), 4)[2]
    query, X, q_uv = _seen_from(ref, P, Rv)
    k = 2 * 4  # its candidates come after the reference's own four rolls, four rolls each; roll 0 first
    seen = nv.visible[k]
    qf = search.describe_query(bb, query, q_uv)
    idx, support = search.choose(qf[seen], X[seen], nv, P)
    assert idx == k and torch.allclose(nv.rotations[idx], Rv)
    assert int(support[k]) > 2 * int(support[0])
    picked = search.pick(nv, idx)
    assert torch.equal(picked[seen], nv.feats[k][seen]) and torch.equal(picked[~seen], nv.feats[0][~seen])
    # the reference as its own query keeps the reference's own features
    idx0, _ = search.choose(nv.feats[0], P, nv, P)
    assert idx0 == 0


def test_the_prefilter_and_the_choice_sample_are_deterministic():
    g = torch.Generator().manual_seed(0)
    f = torch.randn(6, 200, 16, generator=g)
    nv = NovelViews(f, torch.nn.functional.normalize(f, dim=-1), torch.ones(6, 200, dtype=torch.bool),
                    torch.eye(3, dtype=torch.float64).expand(6, 3, 3))
    P = torch.randn(200, 3, generator=g) * 50
    search = NovelViewSearch(prefilter=2, prefilter_points=50, choice_points=100, iters=50)
    idx, support = search.choose(f[4], P, nv, P)  # the query is candidate 4 itself
    assert idx == 4 and int((support >= 0).sum()) == 2
    assert search.choose(f[4], P, nv, P)[1].tolist() == support.tolist()
    with pytest.raises(InputError, match="disagree"):
        search.choose(f[4][:10], P, nv, P)


def test_the_prefilter_over_a_sample_of_the_reference_points():
    """The prefilter's cosines over a seeded sample of the reference's points: the same ranking whether the sample
    was made once with the views or is drawn in the choice, the right candidate kept, the sample's invisible points
    left out, and a negative count refused."""
    g = torch.Generator().manual_seed(1)
    f = torch.randn(6, 200, 16, generator=g)
    vis = torch.rand(6, 200, generator=g) > 0.3
    vis[0] = True
    P = torch.randn(200, 3, generator=g) * 50
    search = NovelViewSearch(prefilter=2, prefilter_points=50, prefilter_ref_points=40, choice_points=100, iters=50)
    sample = torch.sort(search._sample(200)[:40]).values
    unit = torch.nn.functional.normalize(f, dim=-1)
    rot = torch.eye(3, dtype=torch.float64).expand(6, 3, 3)
    plain = NovelViews(f, unit, vis, rot)
    made = NovelViews(f, unit, vis, rot, None, sample, unit[:, sample].contiguous(), vis[:, sample].contiguous())
    q = torch.where(vis[4][:, None], f[4], f[0])
    a, b = search.choose(q, P, plain, P), search.choose(q, P, made, P)
    assert a[0] == b[0] == 4 and torch.equal(a[1], b[1])
    assert int((a[1] >= 0).sum()) == 2
    # the sample's cached features are what the prefilter reads: spoiled there, the ranking follows them
    spoiled = made._replace(sample_unit=-made.sample_unit)
    assert search.choose(q, P, spoiled, P)[1][4] == -1
    with pytest.raises(InputError, match="prefilter_ref_points"):
        NovelViewSearch(prefilter_ref_points=-1)


def test_the_refinement_renders_by_the_query_camera_and_keeps_a_better_agreement():
    """The query is seen from 20 deg, between the grid's 0 and 40 deg: the best candidate's matches give the
    motion, the rendering by the query's camera under it matches better, and is kept."""
    bb = PatchBackbone()
    ref = _plane_view(seed=5)
    P, uv = _points(ref)
    search = NovelViewSearch(tilts=(40.0,), azimuths=4, rolls=1, iters=200, prefilter=0, refine=True)
    nv = search.describe_reference(bb, ref, P, uv)
    query, X, q_uv = _seen_from(ref, P, viewpoint_rotations((20.0,), 4)[1])
    qf = search.describe_query(bb, query, q_uv)
    idx, support = search.choose(qf, X, nv, P)
    feats, refined = search.refine_choice(bb, ref, query, qf, X, nv, P, idx, support)
    assert refined and feats.shape == (300, 75)

    def right(f: torch.Tensor) -> float:  # the share of query points whose nearest neighbour is their own point
        cos = torch.nn.functional.normalize(qf, dim=-1) @ torch.nn.functional.normalize(f, dim=-1).T
        return float((cos.argmax(-1) == torch.arange(300)).float().mean())

    assert right(feats) > right(search.pick(nv, idx)) + 0.02
    # the choice's motions handed on: the same choice, the same refined features, the motion not drawn twice
    motions: dict = {}
    idx_m, support_m = search.choose(qf, X, nv, P, motions)
    assert idx_m == idx and torch.equal(support_m, support) and idx in motions
    feats_m, refined_m = search.refine_choice(bb, ref, query, qf, X, nv, P, idx, support, motions)
    assert refined_m and torch.equal(feats_m, feats)
    assert nv.cloud is not None  # the reference's cloud is kept for the renderings per query
    # a query that is the reference itself keeps the reference's own features: nothing agrees more
    idx0, sup0 = search.choose(nv.feats[0], P, nv, P)
    same, refined0 = search.refine_choice(bb, ref, ref, nv.feats[0], P, nv, P, idx0, sup0)
    assert idx0 == 0 and not refined0 and torch.equal(same, nv.feats[0])


def test_the_estimator_uses_the_novel_views_and_caches_them_per_reference():
    """``PoseEstimator(novel_views=...)``: the rendering the query was taken from is chosen, the reference's
    renderings are made once (its points drawn alike for every query) and a cached answer equals a fresh one."""
    from cogpose.data.views import RGBDView
    from cogpose.estimator import PoseEstimator
    from cogpose.model import COG
    from tiny_model import TINY

    def rgbd(v: SimpleNamespace) -> RGBDView:
        return RGBDView(rgb=v.rgb, depth=v.depth.astype(np.float32), K=v.K, mask=v.mask)

    ref = _plane_view(seed=3, tilt_deg=0.0)
    P, _ = _points(ref)
    Rv = viewpoint_rotations((60.0,), 4)[1]  # seen 60 deg from the side: the texture foreshortened by half
    q60 = rgbd(_seen_from(ref, P, Rv)[0])
    q0 = rgbd(_seen_from(ref, P, torch.eye(3, dtype=torch.float64))[0])
    reference = rgbd(ref)
    opts = {"tilts": (60.0,), "azimuths": 4, "rolls": 1, "iters": 100, "prefilter": 0}

    def make() -> PoseEstimator:
        torch.manual_seed(0)
        return PoseEstimator(COG({**TINY, "feat_dim": 75}), backbone=PatchBackbone(), n_fine=1024, n_coarse=128,
                             novel_views=opts)

    est = make()
    first = est.estimate(q60, reference)
    info = first.extra["novel_view"]
    assert not info["cached"] and abs(info["tilt_deg"] - 60.0) < 1e-6
    assert info["support"] > info["support_own"] >= 0  # the rendering at the query's viewpoint matches better
    np.testing.assert_allclose(info["rotation"], Rv.numpy(), atol=1e-9)
    again = est.estimate(q0, reference)
    assert again.extra["novel_view"]["cached"] and again.extra["novel_view"]["candidate"] == 0
    assert len(est._novel_cache) == 1
    fresh = make().estimate(q0, reference)  # no cache: the same answer
    assert not fresh.extra["novel_view"]["cached"]
    np.testing.assert_allclose(again.T, fresh.T, atol=1e-6)
    assert again.score == pytest.approx(fresh.score, abs=1e-6)
    with pytest.raises(InputError, match="novel_views: not with inplane"):
        PoseEstimator(COG({**TINY, "feat_dim": 75}), backbone=PatchBackbone(), inplane=4, novel_views=True)
    with pytest.raises(InputError, match="novel_views: expected"):
        PoseEstimator(COG({**TINY, "feat_dim": 75}), backbone=PatchBackbone(), novel_views="sideways")


def test_a_reference_generator_draws_the_reference_alike_for_every_query():
    from cogpose.data.sampling import make_pair_sample
    from cogpose.data.views import RGBDView

    views = [_plane_view(seed=s, tilt_deg=t) for s, t in ((0, 20.0), (1, 35.0), (2, 10.0))]
    q1, q2, r = (RGBDView(rgb=v.rgb, depth=v.depth.astype(np.float32), K=v.K, mask=v.mask) for v in views)

    def sample(q: RGBDView) -> dict:
        return make_pair_sample(q, r, 128, 32, 64, generator=torch.Generator().manual_seed(0),
                                reference_generator=torch.Generator().manual_seed(0))

    a, b = sample(q1), sample(q2)
    for k in ("r_points", "r_pix", "r_coarse_idx"):
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["q_points"], b["q_points"])
