"""Pictures (cogpose.vis): sizes, PNG output and that the drawings land where the geometry says."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cogpose.vis.common import BLUE, WHITE, colormap, draw_line, encode_png, project, save_png
from cogpose.vis.heatmap import confidence_heatmaps, densify_confidence
from cogpose.vis.matches import draw_matches, pose_consistent_matches, top_matches_from_plan
from cogpose.vis.overlay import BOX_EDGES, box_corners, draw_pose_overlay

K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
H, W = 120, 160


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _blob(n=800, seed=0):
    """An ellipsoid-ish cloud ~ 60 x 40 x 20 mm centred 500 mm in front of the camera."""
    rng = np.random.default_rng(seed)
    p = rng.standard_normal((n, 3)) * np.array([15.0, 10.0, 5.0])
    return p + np.array([0.0, 0.0, 500.0])


def _gray(value=90):
    return np.full((H, W, 3), value, np.uint8)


def _view_of(pts, rgb=None):
    """An RGBDView whose depth holds ``pts [N, 3]`` at their pixels (mask = valid depth)."""
    from cogpose.data.views import RGBDView

    uv, _ = project(pts, K)
    ij = np.rint(uv).astype(int)
    depth = np.zeros((H, W), np.float32)
    depth[ij[:, 1], ij[:, 0]] = pts[:, 2]
    return RGBDView(rgb=_gray() if rgb is None else rgb, depth=depth, K=K, mask=depth > 0)


def _read_png(path):
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB"))


# --------------------------------------------------------------------------------------------- helpers
def test_project_pixel_centres_and_behind_camera():
    uv, z = project(np.array([[0.0, 0.0, 100.0], [10.0, -5.0, 100.0], [0.0, 0.0, -5.0]]), K)
    np.testing.assert_allclose(uv[0], [79.5, 59.5])
    np.testing.assert_allclose(uv[1], [79.5 + 20.0, 59.5 - 10.0])
    assert np.all(np.isnan(uv[2])) and z[2] < 0


def test_draw_line_clips_and_marks_endpoints():
    img = np.zeros((20, 30, 3), np.uint8)
    draw_line(img, (2, 3), (25, 3), (255, 0, 0), thickness=1)
    assert np.all(img[3, 2:26, 0] == 255) and img[3, 27, 0] == 0 and img[4].max() == 0
    before = img.copy()
    draw_line(img, (-100, -50), (-10, -40), (0, 255, 0))  # entirely outside: nothing
    draw_line(img, (np.nan, 1), (5, 5), (0, 255, 0))  # NaN end: nothing
    assert np.array_equal(img, before)


def test_colormap_ends():
    c = colormap(np.array([0.0, 1.0, 0.5, np.nan]))
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert c[0, 2] > c[0, 0]  # low = blue
    assert c[1, 0] > c[1, 2]  # high = red
    assert np.array_equal(c[3], c[0])  # NaN treated as the minimum


def test_save_png_is_atomic_and_readable(tmp_path):
    img = np.zeros((7, 11, 3), np.uint8)
    img[2, 3] = (1, 2, 3)
    p = save_png(img, tmp_path / "sub" / "x.png")
    back = _read_png(p)
    assert back.shape == (7, 11, 3) and tuple(back[2, 3]) == (1, 2, 3)
    assert [f.name for f in p.parent.iterdir()] == ["x.png"]  # no temporary file left behind
    assert encode_png(img)[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------------------------- overlay
def test_box_corners_encloses_cloud_and_follows_rotation():
    pts = _blob()
    c = box_corners(pts, robust=0.0)
    assert c.shape == (8, 3) and len(BOX_EDGES) == 12
    # all edges axis-parallel in the box frame: each edge joins corners differing in one bit
    lengths = sorted({round(float(np.linalg.norm(c[a] - c[b])), 6) for a, b in BOX_EDGES})
    assert len(lengths) == 3
    R = _rot([0.2, 1.0, 0.3], 0.7)
    c2 = box_corners((pts - 500.0 * np.array([0, 0, 1])) @ R.T, robust=0.0)
    lengths2 = sorted({round(float(np.linalg.norm(c2[a] - c2[b])), 6) for a, b in BOX_EDGES})
    np.testing.assert_allclose(lengths2, lengths, rtol=1e-6)


def test_overlay_draws_blue_estimate_and_white_gt_where_projected(tmp_path):
    pts = _blob()
    rgb = _gray()
    T_est = _T(np.eye(3), [0.0, 0.0, 0.0])
    T_gt = _T(_rot([0, 0, 1], 0.5), [30.0, 0.0, 0.0])
    out = draw_pose_overlay(rgb, K, pts, T_est, T_gt, show_points=False)
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    assert np.array_equal(rgb, _gray())  # input untouched
    changed = np.any(out != rgb, axis=-1)
    assert changed.any()
    # every projected corner of the estimated box is drawn in blue (line ends)
    corners = box_corners(pts)
    uv, _ = project(corners, K)
    blue = np.all(out == np.array(BLUE, np.uint8), axis=-1)
    white = np.all(out == np.array(WHITE, np.uint8), axis=-1)
    for u, v in np.rint(uv).astype(int):
        if 0 <= u < W and 0 <= v < H:
            assert blue[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].any()
    assert white.any()
    # pixels far from both boxes are unchanged
    uv_gt, _ = project(corners @ T_gt[:3, :3].T + T_gt[:3, 3], K)
    allu = np.concatenate([uv[:, 0], uv_gt[:, 0]])
    allv = np.concatenate([uv[:, 1], uv_gt[:, 1]])
    far = np.ones((H, W), bool)
    far[max(int(allv.min()) - 3, 0) : int(allv.max()) + 4, max(int(allu.min()) - 3, 0) : int(allu.max()) + 4] = False
    assert not changed[far].any()
    p = save_png(out, tmp_path / "overlay.png")
    assert p.stat().st_size > 100 and _read_png(p).shape == (H, W, 3)


def test_overlay_box_behind_camera_draws_nothing():
    pts = _blob()
    T_behind = _T(np.eye(3), [0.0, 0.0, -2000.0])
    out = draw_pose_overlay(_gray(), K, pts, T_behind, show_points=True)
    assert np.array_equal(out, _gray())


def test_overlay_moves_with_the_pose():
    pts = _blob()
    a = draw_pose_overlay(_gray(), K, pts, _T(np.eye(3), [0, 0, 0]), show_points=False)
    b = draw_pose_overlay(_gray(), K, pts, _T(np.eye(3), [40.0, 0, 0]), show_points=False)
    cols_a = np.nonzero(np.any(a != 90, axis=(0, 2)))[0]
    cols_b = np.nonzero(np.any(b != 90, axis=(0, 2)))[0]
    # 40 mm at 500 mm with fx = 200 is 16 px to the right
    assert abs((cols_b.mean() - cols_a.mean()) - 16.0) < 2.0


# --------------------------------------------------------------------------------------------- heat map
def test_heatmap_colours_follow_confidence():
    pts = _blob(1500)
    conf = (pts[:, 0] > 0).astype(float)  # right half confident
    uv, _ = project(pts, K)
    mask = np.zeros((H, W), bool)
    ij = np.rint(uv).astype(int)
    mask[ij[:, 1], ij[:, 0]] = True
    heat = densify_confidence((H, W), K, pts, conf, mask)
    assert np.isnan(heat[~mask]).all() and np.isfinite(heat[mask]).all()
    out = confidence_heatmaps(_gray(), K, pts, conf, _gray(120)[:100], K, pts, 1 - conf, mask, mask[:100])
    assert out.shape == (H + 8 + 14, 2 * W + 8, 3)
    left = out[:H, :W].astype(int)
    cx = int(round(K[0, 2]))
    m_right = mask.copy()
    m_right[:, : cx + 3] = False
    m_left = mask.copy()
    m_left[:, cx - 3 :] = False
    red_minus_blue = left[..., 0] - left[..., 2]
    assert red_minus_blue[m_right].mean() > 50 and red_minus_blue[m_left].mean() < -20
    # outside the object the image is only dimmed gray
    g = left[~mask]
    assert np.all(g[:, 0] == g[:, 2]) and g.max() < 90


def test_heatmap_without_mask_fills_near_points_only():
    pts = _blob(400)
    heat = densify_confidence((H, W), K, pts, np.full(len(pts), 0.3))
    filled = np.isfinite(heat)
    assert filled.any() and not filled[:5].any() and np.allclose(heat[filled], 0.3)
    with pytest.raises(Exception, match="confidence"):
        densify_confidence((H, W), K, pts, np.ones(3))


# --------------------------------------------------------------------------------------------- matches
def test_pose_consistent_matches_recover_true_pairs():
    rng = np.random.default_rng(1)
    q = _blob(300, seed=2)
    T = _T(_rot([1, 2, 0.5], 0.6), [10.0, -20.0, 30.0])
    perm = rng.permutation(len(q))
    # reference cloud: query points expressed in the reference frame, shuffled
    Tinv = np.linalg.inv(T)
    r = (q @ Tinv[:3, :3].T + Tinv[:3, 3])[perm]
    conf = np.linspace(0.1, 1.0, len(q))
    pairs, scores = pose_consistent_matches(q, r, T, conf, np.ones(len(r)), k=20)
    assert 5 <= len(pairs) <= 20
    assert np.all(perm[pairs[:, 1]] == pairs[:, 0])  # nearest after alignment is the true partner
    assert np.all(np.diff(scores) <= 1e-12)  # best first


def test_top_matches_from_plan_permutation():
    perm = np.array([3, 0, 4, 1, 2])
    M = np.full((5, 5), 0.01)
    M[np.arange(5), perm] = np.linspace(1.0, 0.5, 5)
    pairs, s = top_matches_from_plan(M, k=3)
    assert pairs.tolist() == [[0, 3], [1, 0], [2, 4]] and np.all(np.diff(s) < 0)


def test_draw_matches_size_lines_and_gt_colours():
    q = _blob(300, seed=3)
    T = _T(_rot([0, 1, 0], 0.3), [5.0, 0.0, 10.0])
    Tinv = np.linalg.inv(T)
    r = q @ Tinv[:3, :3].T + Tinv[:3, 3]
    pairs = np.stack([np.arange(0, 300, 30), np.arange(0, 300, 30)], -1)
    ref_img = _gray(60)[:100]
    out = draw_matches(_gray(), K, q, ref_img, K, r, pairs, T_gt=T)
    assert out.shape == (H, 2 * W + 8, 3)
    green = (out[..., 1] > 150) & (out[..., 0] < 120)
    assert green[:, W : W + 8].any()  # lines cross the gap between the images
    wrong = pairs.copy()
    wrong[:, 1] = wrong[::-1, 1]
    out2 = draw_matches(_gray(), K, q, ref_img, K, r, wrong[:4], T_gt=T)
    red = (out2[..., 0] > 150) & (out2[..., 1] < 120)
    assert red.any()
    plain = draw_matches(_gray(), K, q, ref_img, K, r, np.zeros((0, 2), int))
    assert plain.shape == out.shape and not np.any(plain[:, W : W + 8])
    with pytest.raises(Exception, match="out of range"):
        draw_matches(_gray(), K, q, ref_img, K, r, np.array([[0, 999]]))


# --------------------------------------------------------------------------------------------- clouds
def test_render_aligned_clouds_png(tmp_path):
    pytest.importorskip("matplotlib")
    from cogpose.vis.clouds import render_aligned_clouds

    q = _blob(500)
    good = render_aligned_clouds(q, q, np.eye(3), np.zeros(3), width=400, height=240)
    bad = render_aligned_clouds(q, q, np.eye(3), np.array([200.0, 0, 0]), width=400, height=240)
    assert good.shape == (240, 400, 3) and good.dtype == np.uint8
    assert good.std() > 5  # not a blank canvas
    assert np.any(good != bad)  # the right panel reflects the pose
    assert np.array_equal(good[:, :150], bad[:, :150])  # left panel ("input") does not depend on the pose
    p = save_png(good, tmp_path / "clouds.png")
    assert _read_png(p).shape == (240, 400, 3)


# --------------------------------------------------------------------------------------------- all
def test_make_pictures_from_result():
    pytest.importorskip("matplotlib")
    from cogpose.vis.report import make_pictures

    view = _view_of(_blob(2000))
    p, _ = view.points()
    res = SimpleNamespace(T=np.eye(4), points_query=p, points_reference=p, conf_query=np.ones(len(p)),
                          conf_reference=np.ones(len(p)), score=0.9, extra={})
    pics = make_pictures(view, view, res)
    assert set(pics) == {"overlay", "heatmap", "matches", "clouds"}
    assert pics["overlay"].shape == (H, W, 3)
    assert pics["matches"].shape == (H, 2 * W + 8, 3)
    with pytest.raises(Exception, match="unknown"):
        make_pictures(view, view, res, which=["nope"])


def test_box_ignores_mask_bleeding_onto_background():
    pts = _blob(1000)
    bleed = pts[:40] + np.array([0.0, 0.0, 350.0])  # 4 % of the mask on a wall 35 cm behind the object
    c_clean = box_corners(pts)
    c_bleed = box_corners(np.concatenate([pts, bleed]))
    ext = lambda c: np.ptp(c, axis=0)  # noqa: E731
    assert ext(c_bleed)[2] < 1.3 * ext(c_clean)[2]
    assert np.ptp(box_corners(np.concatenate([pts, bleed]), robust=0.0), axis=0)[2] > 300  # robust=0 keeps all


# --------------------------------------------------------------------------------------------- panel
def test_crop_view_keeps_the_projection_exact():
    from cogpose.vis.panel import crop_box, crop_view

    pts = _blob(2000) + np.array([30.0, 15.0, 0.0])  # off-centre, so the crop is not the middle of the image
    uv, _ = project(pts, K)
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    view = _view_of(pts, rgb)
    w, h = crop_box([view.mask], min_size=(40, 30))
    assert abs(w / h - 4 / 3) < 0.05 and w <= W and h <= H
    c = crop_view(view, (w, h))
    assert c.rgb.shape == (h, w, 3) and c.mask.shape == (h, w)
    assert c.mask.sum() == view.mask.sum()  # the whole object is inside the crop
    uv_c, _ = project(pts, c.K)
    du, dv = np.round(uv - uv_c).astype(int)[0]
    np.testing.assert_allclose(uv - uv_c, np.broadcast_to([du, dv], uv.shape), atol=1e-9)  # a pure shift
    np.testing.assert_array_equal(c.rgb, rgb[dv : dv + h, du : du + w])
    p0, _ = view.points()
    p1, _ = c.points()
    np.testing.assert_allclose(np.sort(p0, axis=0), np.sort(p1, axis=0), atol=1e-6)  # same 3D points
    assert crop_box([view.mask], min_size=(4000, 3000)) == (W, H)  # never larger than the image


def test_make_panel_holds_overlay_heatmap_and_matches():
    from cogpose.vis.panel import make_panel

    view = _view_of(_blob(2000))
    p, _ = view.points()
    res = SimpleNamespace(T=np.eye(4), points_query=p, points_reference=p, conf_query=np.ones(len(p)),
                          conf_reference=np.ones(len(p)), score=0.9, extra={})
    plain = make_panel(view, view, res, T_gt=np.eye(4), crop=False)
    # rows: overlay | reference, the two heat maps + colour bar, the matches; all 2 W + gap wide
    assert plain.shape == (H + 8 + (H + 8 + 14) + 8 + H, 2 * W + 8, 3)
    titled = make_panel(view, view, res, T_gt=np.eye(4), title=["line one", "line two"], crop=False)
    assert titled.shape[0] > plain.shape[0] and titled.shape[1] == plain.shape[1]
    cropped = make_panel(view, view, res, T_gt=np.eye(4))
    assert cropped.dtype == np.uint8 and cropped.shape[1] <= plain.shape[1]
