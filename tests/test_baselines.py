"""Classical / training-free baselines: each recovers a known transform on a rendered pair.

The pair is rendered here with Open3D's RaycastingScene: a procedural asymmetric object (box + cylinder +
sphere + wing) seen by two cameras whose relative rotation is known exactly; depth gets 1 mm Gaussian noise
and the colour of every pixel encodes the model coordinates of the surface point it sees (a "NOCS"
texture), so image features are informative as well.

Tolerances (rotation error of ``T_q_r`` in degrees, and the mean distance between the reference cloud
moved by the estimate and by the ground truth, as a fraction of the object diameter ~110 mm):

================== ========== ======= ===========
method             pair       rot     points
================== ========== ======= ===========
fpfh_ransac        30 deg     10 deg  0.10 d
fpfh_ransac_icp    30 deg     2 deg   0.03 d
icp                15 deg     2 deg   0.03 d
ppf                30 deg     10 deg  0.10 d
ppf_icp            30 deg     2 deg   0.03 d
feat_phs (NOCS)    30 deg     2 deg   0.03 d
feat_phs (xfeat)   30 deg     10 deg  0.10 d
================== ========== ======= ===========
"""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch

from cogpose.errors import DependencyError, InputError

o3d = pytest.importorskip("open3d")


# ----------------------------------------------------------------------------------------------- rendering
def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = np.deg2rad(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _object_mesh():
    parts = [
        (o3d.geometry.TriangleMesh.create_box(80.0, 50.0, 30.0), (-40.0, -25.0, -15.0)),
        (o3d.geometry.TriangleMesh.create_cylinder(radius=12.0, height=60.0, resolution=40), (25.0, 10.0, 40.0)),
        (o3d.geometry.TriangleMesh.create_sphere(radius=18.0, resolution=30), (-30.0, 20.0, 20.0)),
        (o3d.geometry.TriangleMesh.create_box(20.0, 60.0, 12.0), (-10.0, -70.0, -6.0)),
    ]
    mesh = o3d.geometry.TriangleMesh()
    for m, offset in parts:
        m.translate(offset)
        mesh += m
    return mesh


def _render(mesh, T_cam_model: np.ndarray, K: np.ndarray, H: int, W: int, noise_mm: float, seed: int):
    """Ray-cast ``mesh`` at ``T_cam_model``: (rgb uint8 [H, W, 3] NOCS colours, depth float32 mm, mask)."""
    scene = o3d.t.geometry.RaycastingScene()
    R, t = T_cam_model[:3, :3], T_cam_model[:3, 3]
    verts = np.asarray(mesh.vertices)
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = o3d.core.Tensor((verts @ R.T + t).astype(np.float32))
    tm.triangle.indices = o3d.core.Tensor(np.asarray(mesh.triangles).astype(np.int32))
    scene.add_triangles(tm)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    # pixel centres at integer coordinates; z component 1, so t_hit is the depth along the optical axis
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(H, W).astype(np.float64)
    mask = np.isfinite(t_hit)
    z = np.where(mask, t_hit, 0.0)
    p_model = (d * z[..., None] - t) @ R
    lo, hi = verts.min(0), verts.max(0)
    rgb = (np.clip((p_model - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
    rgb[~mask] = 0
    rng = np.random.default_rng(seed)
    depth = np.where(mask, z + rng.normal(0.0, noise_mm, z.shape), 0.0).astype(np.float32)
    return rgb, depth, mask


def make_pair(rel_deg: float, axis=(0.3, 1.0, 0.2), noise_mm: float = 1.0):
    """(query, reference, T_q_r [4, 4], diameter mm): two RGBDViews of the object, ``rel_deg`` apart."""
    from cogpose.data.views import RGBDView

    mesh = _object_mesh()
    K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
    T_r = np.eye(4)
    T_r[:3, :3] = _rot((1.0, 0.2, 0.0), 35.0)
    T_r[:3, 3] = (5.0, -8.0, 520.0)
    T_q = np.eye(4)
    T_q[:3, :3] = _rot(axis, rel_deg) @ T_r[:3, :3]
    T_q[:3, 3] = (-12.0, 6.0, 560.0)
    views = []
    for i, T in enumerate((T_q, T_r)):
        rgb, depth, mask = _render(mesh, T, K, 240, 320, noise_mm, seed=i)
        views.append(RGBDView(rgb=rgb, depth=depth, K=K, mask=mask, pose=T, name=f"synthetic_{i}"))
    verts = np.asarray(mesh.vertices)
    diameter = float(np.sqrt(((verts[:, None] - verts[None]) ** 2).sum(-1)).max())
    return views[0], views[1], T_q @ np.linalg.inv(T_r), diameter


def pose_errors(result, query, reference, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, mean distance in mm of the reference cloud moved by estimate vs GT)."""
    from cogpose.geometry.transforms import rotation_error_deg

    rot = float(rotation_error_deg(np.asarray(result.R), T_gt[:3, :3]))
    pr, _ = reference.points()
    pr = pr.astype(np.float64)
    est = pr @ np.asarray(result.R).T + np.asarray(result.t)
    gt = pr @ T_gt[:3, :3].T + T_gt[:3, 3]
    return rot, float(np.linalg.norm(est - gt, axis=1).mean())


@pytest.fixture(scope="module")
def pair30():
    return make_pair(30.0)


@pytest.fixture(scope="module")
def pair15():
    return make_pair(15.0)


def _check_result(res, query, reference):
    assert 0.0 <= res.score <= 1.0
    assert res.R.shape == (3, 3) and res.t.shape == (3,)
    assert np.allclose(res.R @ res.R.T, np.eye(3), atol=1e-6) and np.linalg.det(res.R) > 0
    assert res.timings["total"] > 0
    assert res.points_query.shape[1] == 3 and res.points_reference.shape[1] == 3
    assert res.conf_query.shape[0] == res.points_query.shape[0]


# ----------------------------------------------------------------------------------------------- renderer sanity
def test_rendered_pair_is_consistent(pair30):
    """The test pair itself: back-projected query points lie on the mesh at the GT pose."""
    query, reference, T, _ = pair30
    assert query.mask.sum() > 2000 and reference.mask.sum() > 2000
    from cogpose.geometry.transforms import rotation_error_deg

    assert abs(float(rotation_error_deg(T[:3, :3], np.eye(3))) - 30.0) < 1e-6
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(_object_mesh()))
    pq, _ = query.points()
    pm = (pq.astype(np.float64) - query.pose[:3, 3]) @ query.pose[:3, :3]
    dist = np.abs(scene.compute_distance(o3d.core.Tensor(pm.astype(np.float32))).numpy())
    assert np.median(dist) < 1.5  # 1 mm depth noise


# ----------------------------------------------------------------------------------------------- Open3D
@pytest.mark.parametrize(
    "method, pair_name, rot_tol, pt_tol",
    [("fpfh_ransac", "pair30", 10.0, 0.10), ("fpfh_ransac_icp", "pair30", 2.0, 0.03), ("icp", "pair15", 2.0, 0.03)],
)
def test_open3d_baselines_recover_transform(method, pair_name, rot_tol, pt_tol, request):
    from cogpose.methods import get_method

    query, reference, T, diameter = request.getfixturevalue(pair_name)
    m = get_method(method)
    assert m.name == method
    res = m.estimate(query, reference)
    _check_result(res, query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < rot_tol, f"{method}: rotation error {rot:.2f} deg"
    assert pts < pt_tol * diameter, f"{method}: point error {pts:.2f} mm"
    assert res.score > 0.5  # most of the reference overlaps the query at the correct pose
    assert 0 < res.extra["diameter_mm"] <= diameter * 1.05


def test_icp_far_from_identity_fails_and_scores_low(pair15):
    """ICP from the identity cannot undo a 120 degree rotation: its score must say so."""
    from cogpose.baselines.registration import ICP

    q, r, T, _ = make_pair(120.0, axis=(0.0, 1.0, 0.0))
    bad = ICP().estimate(q, r)
    good = ICP().estimate(pair15[0], pair15[1])
    assert pose_errors(bad, q, r, T)[0] > 20.0
    assert bad.score < good.score


def test_fpfh_ransac_is_seeded(pair30):
    from cogpose.baselines.registration import FPFHRansacICP

    query, reference, _, _ = pair30
    a = FPFHRansacICP(seed=3).estimate(query, reference)
    b = FPFHRansacICP(seed=3).estimate(query, reference)
    # Open3D runs RANSAC on several threads; after ICP the seeded runs agree to well below a millimetre
    assert np.abs(a.t - b.t).max() < 1.0 and np.abs(a.R - b.R).max() < 1e-2


def test_outlier_removal_drops_background_sliver(pair30):
    """Real masks contain background depth; a detached sliver 30 cm behind the object is removed."""
    from cogpose.baselines.common import estimate_diameter, load_cloud

    query = pair30[0]
    depth = query.depth.copy()
    mask = query.mask.copy()
    ys, xs = np.nonzero(mask)
    sel = (ys == ys.min())  # top row of the object
    depth[ys[sel], xs[sel]] += 300.0
    view = type(query)(rgb=query.rgb, depth=depth, K=query.K, mask=mask)
    raw = load_cloud(view, "query", remove_outliers=False)
    clean = load_cloud(view, "query")
    assert clean.points.shape[0] == raw.points.shape[0] - int(sel.sum())
    assert estimate_diameter(clean.points) < estimate_diameter(raw.points) - 100


# ----------------------------------------------------------------------------------------------- OpenCV PPF
@pytest.mark.parametrize("method, rot_tol, pt_tol", [("ppf", 10.0, 0.10), ("ppf_icp", 2.0, 0.03)])
def test_ppf_baselines_recover_transform(method, rot_tol, pt_tol, pair30):
    pytest.importorskip("cv2")
    from cogpose.methods import get_method

    query, reference, T, diameter = pair30
    m = get_method(method)
    res = m.estimate(query, reference)
    _check_result(res, query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < rot_tol, f"{method}: rotation error {rot:.2f} deg"
    assert pts < pt_tol * diameter, f"{method}: point error {pts:.2f} mm"
    assert res.extra["num_votes"] > 0 and res.score == pytest.approx(min(res.extra["num_votes"] / res.extra["vote_norm"], 1.0))


def test_ppf_opencv_icp_option(pair30):
    pytest.importorskip("cv2")
    from cogpose.baselines.ppf import PPFICP

    query, reference, T, diameter = pair30
    res = PPFICP(icp="opencv", n_refine=1).estimate(query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < 5.0 and pts < 0.05 * diameter


# ----------------------------------------------------------------------------------------------- feat_phs
class NOCSBackbone(torch.nn.Module):
    """Test backbone: the crop colour at each point (the rendered NOCS texture), multi-frequency encoded."""

    dim = 24

    def forward(self, images: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        B, S = images.shape[0], images.shape[1]
        u = uv[..., 0].round().long().clamp(0, S - 1)
        v = uv[..., 1].round().long().clamp(0, S - 1)
        col = torch.stack([images[b, v[b], u[b]] for b in range(B)]).float() / 255.0  # [B, N, 3]
        x = col[..., None] * (torch.tensor([1.0, 2.0, 4.0, 8.0]) * np.pi)
        return torch.nn.functional.normalize(torch.cat([x.sin(), x.cos()], -1).flatten(-2), dim=-1)


def test_feat_phs_recovers_transform(pair30):
    from cogpose.baselines.feat_phs import FeatPHS

    query, reference, T, diameter = pair30
    m = FeatPHS(backbone=NOCSBackbone())
    res = m.estimate(query, reference)
    _check_result(res, query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < 2.0 and pts < 0.03 * diameter, (rot, pts)
    assert res.score > 0.8 and res.extra["n_valid_hypotheses"] > 1000
    # Several seeds, not one: the bound is for the inlier re-fit (0.04-0.31 deg on seeds 0-29), while the raw
    # 3-point hypothesis it starts from is off by 1-3.5 deg. A re-fit dropped on float rounding (an exact ">="
    # between two differently batched scores) once passed or failed this test by the seed and the CPU's BLAS path.
    for seed in (1, 2, 3):
        r = FeatPHS(backbone=NOCSBackbone(), seed=seed).estimate(query, reference)
        assert pose_errors(r, query, reference, T)[0] < 2.0, (seed, pose_errors(r, query, reference, T))
    # deterministic for a fixed seed
    res2 = FeatPHS(backbone=NOCSBackbone()).estimate(query, reference)
    assert np.allclose(res.T, res2.T)


def test_feat_phs_icp_refinement(pair30):
    from cogpose.baselines.feat_phs import FeatPHS

    query, reference, T, diameter = pair30
    res = FeatPHS(backbone=NOCSBackbone(), refine="icp", n_hypotheses=500).estimate(query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < 2.0 and pts < 0.03 * diameter, (rot, pts)


def test_feat_phs_default_backbone(pair30):
    """The registered method with its default backbone (xfeat_mnv2) on the textured pair."""
    from cogpose.methods import get_method

    try:
        m = get_method("feat_phs")
    except DependencyError as exc:
        pytest.skip(f"xfeat_mnv2 backbone unavailable: {exc}")
    query, reference, T, diameter = pair30
    res = m.estimate(query, reference)
    rot, pts = pose_errors(res, query, reference, T)
    assert rot < 10.0 and pts < 0.10 * diameter, (rot, pts)


def test_feat_phs_matching_and_scoring_units():
    from cogpose.baselines.feat_phs import mutual_matches, sample_triplets, score_hypotheses
    from cogpose.geometry.transforms import random_rotation

    g = torch.Generator().manual_seed(0)
    # mutual nearest neighbours recover a permutation of distinct features
    F = torch.nn.functional.normalize(torch.randn(50, 16, generator=g), dim=-1)
    perm = torch.randperm(50, generator=g)
    valid = torch.ones(50, dtype=torch.bool)
    iq, ir, sim = mutual_matches(F[perm], F, valid, valid)
    assert iq.numel() == 50 and torch.equal(ir, perm[iq]) and torch.allclose(sim, torch.ones(50), atol=1e-5)
    # invalid (padding) points never match
    vq = valid.clone()
    vq[:10] = False
    iq2, _, _ = mutual_matches(F[perm], F, vq, valid)
    assert (iq2 >= 10).all()
    # triplets: distinct indices, weighted towards heavy matches
    w = torch.ones(20)
    w[0] = 1000.0
    tri = sample_triplets(w, 500, generator=g)
    assert tri.shape == (500, 3)
    assert (tri[:, 0] != tri[:, 1]).all() and (tri[:, 1] != tri[:, 2]).all() and (tri[:, 0] != tri[:, 2]).all()
    assert ((tri == 0).any(1)).float().mean() > 0.9
    # the expanded-distance scorer equals the direct computation
    pr = torch.randn(200, 3, generator=g) * 50 + torch.tensor([0.0, 0.0, 600.0])
    R = random_rotation(300, generator=g)
    t = torch.randn(300, 3, generator=g) * 20
    pq = pr @ R[0].T + t[0]
    s = torch.rand(200, generator=g)
    score, err = score_hypotheses(R, t, pr, pq, s, tau=15.0)
    d = (torch.einsum("hij,kj->hki", R, pr) + t[:, None] - pq).norm(dim=-1)
    inl = (d < 15.0).float()
    assert torch.allclose(score, (inl * s).sum(-1) / s.sum(), atol=1e-5)
    assert score[0] == pytest.approx(1.0) and int(score.argmax()) == 0
    assert torch.allclose(err, (d * inl).sum(-1) / inl.sum(-1).clamp_min(1), atol=1e-2)


def test_feat_phs_rejects_featureless_backbone():
    from cogpose.baselines.feat_phs import FeatPHS

    class Empty(torch.nn.Module):
        dim = 0

    with pytest.raises(InputError, match="backbone"):
        FeatPHS(backbone=Empty())
    with pytest.raises(InputError, match="refine"):
        FeatPHS(backbone=NOCSBackbone(), refine="bogus")


# ----------------------------------------------------------------------------------------------- dependencies / inputs
def test_missing_open3d_raises_dependency_error(monkeypatch):
    from cogpose.baselines.registration import ICP, FPFHRansac, FPFHRansacICP

    monkeypatch.setitem(sys.modules, "open3d", None)
    for cls in (FPFHRansac, FPFHRansacICP, ICP):
        with pytest.raises(DependencyError, match="open3d"):
            cls()
    from cogpose.baselines.feat_phs import FeatPHS

    with pytest.raises(DependencyError, match="open3d"):
        FeatPHS(backbone=NOCSBackbone(), refine="icp")


def test_missing_cv2_or_contrib_raises_dependency_error(monkeypatch):
    from cogpose.baselines.ppf import PPF, PPFICP

    monkeypatch.setitem(sys.modules, "cv2", None)
    for cls in (PPF, PPFICP):
        with pytest.raises(DependencyError, match="cv2"):
            cls()
    monkeypatch.setitem(sys.modules, "cv2", types.ModuleType("cv2"))  # OpenCV without contrib modules
    with pytest.raises(DependencyError, match="contrib"):
        PPF()


def test_missing_backbone_dependency_raises_at_construction(monkeypatch):
    import cogpose.features as features
    from cogpose.baselines.feat_phs import FeatPHS

    def broken(name, **opts):
        raise DependencyError(f"backbone {name}: weights package not installed")

    monkeypatch.setattr(features, "build_backbone", broken)
    with pytest.raises(DependencyError):
        FeatPHS()


def test_feat_phs_dinov2_asks_for_dinov2(monkeypatch):
    import cogpose.features as features
    from cogpose.methods import get_method

    asked = []

    def fake_build(name, **opts):
        asked.append((name, opts))
        return NOCSBackbone()

    monkeypatch.setattr(features, "build_backbone", fake_build)
    m = get_method("feat_phs_dinov2", backbone_opts={"path": "/nowhere"})
    assert m.name == "feat_phs_dinov2" and asked == [("dinov2", {"path": "/nowhere"})]
    assert get_method("feat_phs").name == "feat_phs" and asked[-1][0] == "xfeat_mnv2"


def test_empty_view_is_an_input_error(pair30):
    from cogpose.baselines.registration import FPFHRansac

    query, reference, _, _ = pair30
    empty = type(query)(rgb=query.rgb, depth=query.depth, K=query.K, mask=np.zeros_like(query.mask))
    with pytest.raises(InputError, match="query"):
        FPFHRansac().estimate(empty, reference)


# ----------------------------------------------------------------------------------------------- real data
@pytest.mark.slow
@pytest.mark.data
@pytest.mark.parametrize("method", ["fpfh_ransac_icp", "ppf_icp", "icp"])
def test_real_pair_ycbv(method, ycbv_root):
    """Two frames of one YCB-Video scene (image 1 vs 20, same object): refined baselines agree with the GT."""
    from cogpose.data.bop import BopDataset
    from cogpose.methods import get_method

    ds = BopDataset(ycbv_root)
    scene = ds.scene_ids[0]
    ims = ds.image_ids(scene)
    q = ds.view(scene, ims[0], 0)
    r = ds.view(scene, ims[-1], 0)
    T = q.pose @ np.linalg.inv(r.pose)
    res = get_method(method).estimate(q, r)
    rot, pts = pose_errors(res, q, r, T)
    assert rot < 5.0 and pts < 10.0, (rot, pts)
