import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.geometry.pointcloud import (
    backproject,
    chamfer_distance,
    farthest_point_sample,
    knn,
    nn_distance,
    pairwise_sq_dist,
    project,
    random_subsample,
)


def test_backproject_roundtrip_and_pixel_convention():
    K = np.array([[500.0, 0, 320.0], [0, 510.0, 240.0], [0, 0, 1]])
    depth = np.zeros((480, 640), np.float32)
    depth[240, 320] = 1000.0  # principal point pixel -> on the optical axis (pixel centres at integers)
    depth[100, 50] = 2000.0
    depth[10, 10] = np.nan
    mask = np.ones((480, 640), bool)
    mask[100, 50] = False
    pts, uv = backproject(depth, K, mask)
    assert pts.dtype == np.float32 and uv.dtype == np.int64
    assert pts.shape == (1, 3)
    np.testing.assert_allclose(pts[0], [0, 0, 1000.0])
    np.testing.assert_array_equal(uv[0], [320, 240])
    pts, uv = backproject(depth, K)
    assert len(pts) == 2
    np.testing.assert_allclose(project(pts.astype(np.float64), K), uv, atol=1e-4)


def test_backproject_errors():
    with pytest.raises(InputError, match="mask"):
        backproject(np.ones((4, 4)), np.eye(3), np.ones((5, 4), bool))
    with pytest.raises(InputError, match="K"):
        backproject(np.ones((4, 4)), np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="depth"):
        backproject(np.ones((4, 4, 1)), np.eye(3))


def test_fps_properties():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 2000, 3, generator=g)
    idx = farthest_point_sample(x, 64)
    assert idx.shape == (3, 64)
    assert all(len(set(i.tolist())) == 64 for i in idx)  # no repeats
    assert torch.equal(idx, farthest_point_sample(x, 64))  # deterministic
    # FPS covers the cloud better than random picks: smaller max distance to the sample
    sel = torch.gather(x, 1, idx[..., None].expand(-1, -1, 3))
    rnd = x[:, :64]
    cover_fps = nn_distance(x, sel)[0].max(-1).values
    cover_rnd = nn_distance(x, rnd)[0].max(-1).values
    assert (cover_fps < cover_rnd).all()
    # invalid points are never picked
    valid = torch.rand(3, 2000, generator=g) > 0.5
    idx = farthest_point_sample(x, 32, valid=valid)
    assert torch.gather(valid, 1, idx).all()
    idx_r = farthest_point_sample(x, 32, random_start=True, generator=torch.Generator().manual_seed(1))
    assert idx_r.shape == (3, 32)


def test_farthest_point_sample_is_the_greedy_definition():
    """Each pick is the valid point farthest from the picks before it (first maximum on ties), the first the first
    valid point: checked against a direct implementation of that definition, with and without invalid points."""
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 300, 3, generator=g) * 100
    valid = torch.rand(2, 300, generator=g) > 0.2
    got = farthest_point_sample(x, 40, valid=valid)
    for b in range(2):
        pts, ok = x[b].double(), valid[b]
        picks = [int(torch.nonzero(ok)[0])]
        for _ in range(39):
            d = torch.cdist(pts, pts[picks]).min(1).values.masked_fill(~ok, -1.0)
            picks.append(int(d.argmax()))
        assert got[b].tolist() == picks


def test_random_subsample_pads_with_validity():
    pts = torch.arange(30, dtype=torch.float32).reshape(10, 3)
    s = random_subsample(pts, 4, generator=torch.Generator().manual_seed(0))
    assert s.points.shape == (4, 3) and s.valid.all() and len(set(s.idx.tolist())) == 4
    s = random_subsample(pts, 25, generator=torch.Generator().manual_seed(0))
    assert s.points.shape == (25, 3)
    assert s.valid.sum() == 10 and set(s.idx[s.valid].tolist()) == set(range(10))
    assert torch.equal(s.points, pts[s.idx])
    with pytest.raises(InputError):
        random_subsample(torch.zeros(0, 3), 4)
    s_np = random_subsample(pts.numpy(), 5)
    assert isinstance(s_np.points, np.ndarray)


def test_knn_and_distances_match_brute_force():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    y = torch.randn(2, 70, 3, generator=g, dtype=torch.float64)
    d = pairwise_sq_dist(x, y)
    brute = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)
    assert torch.allclose(d, brute, atol=1e-10)
    d2, idx = knn(x, y, 5, chunk=7)
    assert torch.allclose(d2, brute.sort(-1).values[..., :5], atol=1e-10)
    dist, i1 = nn_distance(x, y)
    assert torch.equal(i1, brute.argmin(-1))
    assert torch.allclose(chamfer_distance(x, x), torch.zeros(2, dtype=torch.float64))
    c = chamfer_distance(x, y)
    assert torch.allclose(c, 0.5 * (brute.min(-1).values.sqrt().mean(-1) + brute.min(-2).values.sqrt().mean(-1)))
