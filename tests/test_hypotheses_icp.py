"""Point-to-plane ICP, PCA normals, RANSAC-style hypotheses and their verification (free-space test)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogpose.geometry.icp import estimate_normals, icp_point_to_plane
from cogpose.geometry.transforms import axis_angle_to_matrix
from cogpose.matching.hypotheses import free_space_violation, sample_hypotheses, score_hypotheses

pytestmark = pytest.mark.usefixtures("one_thread")


def _surface(n: int = 900, seed: int = 0) -> torch.Tensor:
    """A wavy, non-symmetric patch (mm) in front of a camera at the origin."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(n, 2, generator=g) * 80 - 40
    z = 400 + 8 * torch.sin(uv[:, 0] / 9) + 6 * torch.cos(uv[:, 1] / 7) + 0.02 * uv[:, 0] * uv[:, 1]
    return torch.cat([uv, z[:, None]], 1)


def _pose(deg: float, axis=(0.3, -0.5, 0.8), t=(4.0, -3.0, 6.0)):
    a = torch.tensor(axis, dtype=torch.float32)
    R = axis_angle_to_matrix(a / a.norm() * math.radians(deg))
    return R, torch.tensor(t)


def test_normals_are_unit_and_face_the_camera():
    X = _surface()[None]
    n = estimate_normals(X)
    assert torch.allclose(n.norm(dim=-1), torch.ones(1, 900), atol=1e-4)
    assert ((n * X).sum(-1) < 0).all()
    # a plane z = 400: normals are -z
    P = torch.cat([torch.rand(1, 300, 2) * 50, torch.full((1, 300, 1), 400.0)], -1)
    assert torch.allclose(estimate_normals(P)[..., 2], -torch.ones(1, 300), atol=1e-4)


def test_icp_recovers_a_small_misalignment_on_other_samples():
    dst = _surface(900, 0)
    R, t = _pose(8.0)
    src_world = _surface(900, 1)  # other samples of the same surface
    src = (src_world - t) @ R  # src = R^T (x - t): dst ~= R src + t
    res = icp_point_to_plane(src[None], dst[None], estimate_normals(dst[None]), torch.eye(3)[None], torch.zeros(1, 3),
                             max_dist=30.0, min_dist=2.0, iters=30)  # fmt: skip
    err = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(res.R[0].T @ R)) - 1) / 2))))
    assert err < 0.3 and (res.t[0] - t).norm() < 1.0
    assert res.inlier_frac[0] > 0.6 and res.rmse[0] < 0.5  # final gate 2 mm ~ the 2.7 mm sample spacing
    # identical samples: exact
    same = (dst - t) @ R
    res = icp_point_to_plane(same[None], dst[None], estimate_normals(dst[None]), torch.eye(3)[None], torch.zeros(1, 3),
                             max_dist=30.0, min_dist=2.0, iters=30)  # fmt: skip
    assert torch.allclose(res.R[0], R, atol=1e-4) and torch.allclose(res.t[0], t, atol=1e-2)


def test_hypotheses_find_the_pose_among_mostly_wrong_matches():
    Q = _surface(400, 2)  # reference points
    R, t = _pose(120.0, t=(10.0, 5.0, -20.0))
    P = (Q - t) @ R  # query points: Q = R P + t
    g = torch.Generator().manual_seed(0)
    N = P.shape[0]
    idx = torch.randint(N, (N,), generator=g)  # 80 % wrong matches
    good = torch.rand(N, generator=g) < 0.2
    idx[good] = torch.arange(N)[good]
    w = torch.ones(N)
    Rh, th, ok = sample_hypotheses(P[None], Q[None], idx[None], w[None], 128, torch.tensor([110.0]), generator=g)
    assert Rh.shape == (1, 128, 3, 3) and th.shape == (1, 128, 3) and ok.shape == (1, 128)
    s = score_hypotheses(Rh[0], th[0], P, Q, torch.ones(N), torch.ones(N), None, None, torch.tensor(3.0))
    best = int(s.argmax())
    err = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(Rh[0, best].T @ R)) - 1) / 2))))
    assert err < 5.0 and s[best] > 0.5
    # the true pose scores 1 (every point explained), a wrong one much less
    s_true = score_hypotheses(R[None], t[None], P, Q, torch.ones(N), torch.ones(N), None, None, torch.tensor(3.0))
    assert s_true.item() == pytest.approx(1.0)
    Rw, tw = _pose(60.0)
    assert score_hypotheses(Rw[None], tw[None], P, Q, torch.ones(N), torch.ones(N), None, None, torch.tensor(3.0)) < 0.3
    # appearance agreement: features that disagree lower the score of the true pose
    F = torch.nn.functional.normalize(torch.randn(N, 8, generator=g), dim=-1)
    assert score_hypotheses(R[None], t[None], P, Q, torch.ones(N), torch.ones(N), F, F, torch.tensor(3.0)) > 0.99
    assert score_hypotheses(R[None], t[None], P, Q, torch.ones(N), torch.ones(N), F, -F, torch.tensor(3.0)) < 0.01


def test_free_space_violation():
    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = torch.full((48, 64), 500.0)
    depth[:, :10] = 0  # no measurement there
    behind = torch.tensor([[[0.0, 0.0, 600.0], [10.0, 5.0, 520.0]]])
    front = torch.tensor([[[0.0, 0.0, 300.0], [10.0, 5.0, 480.0]]])
    unknown = torch.tensor([[[-120.0, 0.0, 300.0], [0.0, 0.0, 300.0]]])  # first projects onto missing depth
    m = torch.tensor(10.0)
    assert free_space_violation(behind, depth, K, m).item() == 0.0
    assert free_space_violation(front, depth, K, m).item() == 1.0
    assert free_space_violation(unknown, depth, K, m).item() == 1.0  # only the known pixel counts
    assert free_space_violation(torch.cat([behind, front]), depth, K, m).tolist() == [0.0, 1.0]


def test_free_space_window_forgives_silhouette_edges():
    """An object surface at 500 mm before a wall at 1000 mm: a surface point that projects 2 px beside the
    object's silhouette is a free-space violation against its own pixel (the wall), not against the nearest
    surface within a 5 px window; a point well away from the object still is one."""
    from cogpose.matching.hypotheses import nearest_surface

    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = torch.full((48, 64), 1000.0)
    depth[14:34, 22:42] = 500.0  # the object's pixels
    depth[0, 0] = 0.0  # a missing pixel stays missing unless a neighbour is measured
    near_edge = torch.tensor([[[(43 - 32) * 5.0, 0.0, 500.0]]])  # u = 43: 2 px right of the silhouette
    far_away = torch.tensor([[[(60 - 32) * 5.0, 0.0, 500.0]]])  # u = 60
    m = torch.tensor(10.0)
    d1, d5 = nearest_surface(depth, 1, "cpu"), nearest_surface(depth, 5, "cpu")
    assert torch.equal(d1, depth) and d5.shape == depth.shape
    assert free_space_violation(near_edge, d1, K, m).item() == 1.0
    assert free_space_violation(near_edge, d5, K, m).item() == 0.0
    assert free_space_violation(far_away, d5, K, m).item() == 1.0
    hole = torch.zeros(8, 8)
    assert (nearest_surface(hole, 5, "cpu") == 0).all()  # no measurement in the window: still none


def test_nearest_neighbours_gpu_path_agrees_with_the_tree():
    """The brute-force path (the one a GPU takes) and the k-d tree give the same neighbours, with a validity mask
    and within an upper bound (beyond it the tree says inf, the brute force the true, larger distance)."""
    from cogpose.geometry.icp import NearestNeighbours

    pytest.importorskip("scipy")
    g = torch.Generator().manual_seed(0)
    y = torch.rand(2, 300, 3, generator=g, dtype=torch.float64) * 100
    valid = torch.rand(2, 300, generator=g) > 0.3
    x = torch.rand(2, 500, 3, generator=g, dtype=torch.float64) * 120 - 10
    d_t, i_t = NearestNeighbours(y, valid, backend="tree")(x)
    d_b, i_b = NearestNeighbours(y, valid, backend="torch")(x)
    assert torch.allclose(d_t, d_b) and torch.equal(i_t, i_b)
    assert bool(valid.gather(1, i_b).all())
    d_t, i_t = NearestNeighbours(y, valid, backend="tree")(x, upper=8.0)
    d_b, i_b = NearestNeighbours(y, valid, backend="torch")(x, upper=8.0)
    near = d_b < 8.0
    assert torch.allclose(d_t[near], d_b[near]) and torch.equal(i_t[near], i_b[near])
    assert torch.isinf(d_t[~near]).all() and bool(near.any()) and bool((~near).any())
    with pytest.raises(ValueError, match="backend"):
        NearestNeighbours(y, valid, backend="faiss")



def _law_without_replacement(w: list[float]) -> dict[tuple[int, int, int], float]:
    """P(a, b, c) of drawing three indices one after another, each proportional to its weight among the rest."""
    W, law = sum(w), {}
    for a in range(len(w)):
        for b in range(len(w)):
            for c in range(len(w)):
                if len({a, b, c}) == 3:
                    law[(a, b, c)] = w[a] / W * w[b] / (W - w[a]) * w[c] / (W - w[a] - w[b])
    return law


@pytest.mark.parametrize("tries", [8, 1])
def test_draw_triples_follows_the_law_of_drawing_without_replacement(tries):
    """draw_triples draws what torch.multinomial(w, 3, replacement=False) draws: three distinct indices, each
    proportional to its weight among the indices not yet drawn (tries=1 sends most repeats through the fallback)."""
    from cogpose.matching.hypotheses import draw_triples

    w = [5.0, 3.0, 1.0, 1.0, 0.5]
    n = 60_000
    g = torch.Generator().manual_seed(0)
    d = draw_triples(torch.tensor([w, w[::-1]]), n, generator=g, tries=tries)
    assert d.shape == (2, n, 3) and d.dtype == torch.long
    assert bool((d[..., 0] != d[..., 1]).all() & (d[..., 0] != d[..., 2]).all() & (d[..., 1] != d[..., 2]).all())
    for row, ww in ((0, w), (1, w[::-1])):
        law = _law_without_replacement(ww)
        keys = (d[row, :, 0] * 25 + d[row, :, 1] * 5 + d[row, :, 2]).bincount(minlength=125).double() / n
        worst = max(abs(float(keys[a * 25 + b * 5 + c]) - p) for (a, b, c), p in law.items())
        assert worst < 0.006  # the largest cell's standard error is ~0.0015
        assert float(sum(keys[a * 25 + b * 5 + c] for (a, b, c) in law)) == pytest.approx(1.0)


def test_draw_triples_with_the_weight_on_two_indices():
    """Two heavy indices and one light one: the third place must go to the light one (the fallback path)."""
    from cogpose.matching.hypotheses import draw_triples

    w = torch.tensor([[1e6, 1e6, 1.0, 1e-12, 1e-12]])
    d = draw_triples(w, 500, generator=torch.Generator().manual_seed(1))[0]
    assert sorted(set(d[:, 0].tolist()) | set(d[:, 1].tolist())) == [0, 1]
    assert bool((d[:, 2] == 2).all())
    with pytest.raises(ValueError, match="at least 3"):
        draw_triples(torch.ones(1, 2), 4)


def test_normals_from_the_tree_equal_the_brute_force_ones():
    """The k-d tree's neighbours (CPU) and the distance matrix's (GPU path) give the same normals, with a mask."""
    pytest.importorskip("scipy")
    from cogpose.geometry.icp import NearestNeighbours

    P = torch.stack([_surface(600, 3), _surface(600, 4)]).double()
    valid = torch.rand(2, 600, generator=torch.Generator().manual_seed(2)) > 0.2
    idx = NearestNeighbours(P, valid).knn(P, 12)
    d = torch.cdist(P, P).masked_fill(~valid[:, None, :], float("inf"))
    assert torch.equal(idx, d.topk(12, dim=-1, largest=False).indices)
    n_tree = estimate_normals(P, valid)
    old = NearestNeighbours.default_backend
    try:
        NearestNeighbours.default_backend = "torch"
        n_brute = estimate_normals(P, valid)
    finally:
        NearestNeighbours.default_backend = old
    assert torch.allclose(n_tree, n_brute, atol=1e-12)
    few = torch.zeros(2, 600, dtype=torch.bool).index_fill_(1, torch.arange(5), True)
    assert NearestNeighbours(P, few).knn(P, 12) is None
