"""In-plane rotation search (cogpose.features.inplane): crops and pixels rotate together; the search undoes a roll."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.features.inplane import InPlaneSearch, rotate_crops, rotate_pixels
from patch_backbone import PatchBackbone


@pytest.mark.parametrize("theta", [math.pi / 2, math.pi, 3 * math.pi / 2, -math.pi / 2, 1.0, -0.7, 2.5])
def test_a_pixel_moves_where_rotate_pixels_says(theta):
    S = 33
    img = torch.zeros(1, S, S, 3, dtype=torch.uint8)
    img[0, 6, 21] = 255  # row v = 6, column u = 21
    out = rotate_crops(img, theta)
    v, u = divmod(int(out[0, :, :, 0].float().argmax()), S)
    want = rotate_pixels(torch.tensor([[21.0, 6.0]]), S, theta)[0]
    assert abs(u - float(want[0])) <= 0.5 + 1e-6 and abs(v - float(want[1])) <= 0.5 + 1e-6


def test_quarter_turns_are_exact_and_agree_with_the_interpolated_path():
    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, 24, 24, 3), dtype=torch.uint8, generator=g)
    for q in range(4):
        exact = rotate_crops(img, q * math.pi / 2)
        near = rotate_crops(img, q * math.pi / 2 + 1e-7)  # the grid_sample path at almost the same angle
        assert torch.equal(exact, near)
    assert torch.equal(rotate_crops(rotate_crops(img, math.pi / 2), -math.pi / 2), img)
    uv = torch.rand(5, 2) * 23
    back = rotate_pixels(rotate_pixels(uv, 24, 0.8), 24, -0.8)
    assert torch.allclose(back, uv, atol=1e-5)


def test_bad_inputs():
    with pytest.raises(InputError, match="square crops"):
        rotate_crops(torch.zeros(1, 10, 12, 3, dtype=torch.uint8), 0.3)
    with pytest.raises(InputError, match="angles"):
        InPlaneSearch(angles=0)
    with pytest.raises(InputError, match="iters"):
        InPlaneSearch(iters=0)


def _rolled_pair(roll_quarters: int, S: int = 48, N: int = 200, seed: int = 0):
    """A textured reference crop and the query = the same view after a camera roll of ``roll_quarters`` x 90 deg
    about the optical axis through the crop centre (a rigid rotation of the points about z)."""
    rng = np.random.default_rng(seed)
    ref = torch.from_numpy(rng.integers(0, 256, (1, S, S, 3), dtype=np.uint8))
    uv = torch.from_numpy(rng.choice(np.arange(4, S - 4), (1, N, 2))).float()
    z = torch.from_numpy(rng.uniform(400, 500, (1, N))).float()
    f, c = 60.0, (S - 1) / 2

    def backproject(pix):
        return torch.stack([(pix[..., 0] - c) * z / f, (pix[..., 1] - c) * z / f, z], -1)

    theta = roll_quarters * math.pi / 2
    q_img, q_uv = rotate_crops(ref, theta), rotate_pixels(uv, S, theta)
    valid = torch.ones(1, N, dtype=torch.bool)
    return q_img, q_uv, backproject(q_uv), ref, uv, backproject(uv), valid


def test_the_search_undoes_a_camera_roll():
    bb = PatchBackbone()
    q_img, q_uv, q_pts, r_img, r_uv, r_pts, valid = _rolled_pair(1)
    search = InPlaneSearch(angles=4, iters=100)
    qf, rf = bb(q_img, q_uv), bb(r_img, r_uv)
    allk = search.describe(bb, q_img, q_uv)
    assert allk.shape == (4, 1, 200, 75) and torch.equal(allk[0], qf)
    idx, support = search.choose(allk, rf, q_pts, r_pts, valid, valid)
    assert int(idx[0]) == 3  # rotating the query by 270 deg undoes the 90 deg roll
    assert torch.allclose(allk[3], rf)  # the same patches, so every match is right
    assert int(support[3, 0]) >= 180 and int(support[0, 0]) < 100  # (a few drawn pixels repeat: not mutual)
    chosen, k = search(bb, q_img, q_uv, qf, rf, q_pts, r_pts, valid, valid)
    assert torch.equal(chosen, allk[3]) and int(k[0]) == 3
    # an unrolled pair keeps its own features; angles=1 is the identity
    q_img, q_uv, q_pts, r_img, r_uv, r_pts, valid = _rolled_pair(0)
    qf, rf = bb(q_img, q_uv), bb(r_img, r_uv)
    assert int(search(bb, q_img, q_uv, qf, rf, q_pts, r_pts, valid, valid)[1][0]) == 0
    same, k = InPlaneSearch(angles=1)(bb, q_img, q_uv, qf, rf, q_pts, r_pts, valid, valid)
    assert same is qf and int(k[0]) == 0


def test_the_choice_is_per_pair_and_deterministic():
    bb = PatchBackbone()
    pairs = [_rolled_pair(q, seed=q) for q in (1, 2)]
    cat = [torch.cat([p[i] for p in pairs]) for i in range(7)]
    q_img, q_uv, q_pts, r_img, r_uv, r_pts, valid = cat
    search = InPlaneSearch(angles=4, iters=50)
    _, k = search(bb, q_img, q_uv, bb(q_img, q_uv), bb(r_img, r_uv), q_pts, r_pts, valid, valid)
    assert k.tolist() == [3, 2]
    for i, p in enumerate(pairs):  # alone, each pair gets the same consensus as inside the batch
        q_img, q_uv, q_pts, r_img, r_uv, r_pts, valid = p
        allk = search.describe(bb, q_img, q_uv)
        alone = search.choose(allk, bb(r_img, r_uv), q_pts, r_pts, valid, valid)[1]
        allk2 = search.describe(bb, cat[0], cat[1])
        both = search.choose(allk2, bb(cat[3], cat[4]), cat[2], cat[5], cat[6], cat[6])[1]
        assert torch.equal(alone[:, 0], both[:, i])


def test_roll_index_and_camera_roll():
    from cogpose.geometry.transforms import axis_angle_to_matrix, camera_roll
    from cogpose.matching.hypotheses import roll_index

    for phi in (0.3, -2.0, 3.0):
        Rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, phi]))
        swing = axis_angle_to_matrix(torch.tensor([0.5, -0.2, 0.0]))  # about an axis in the image plane
        assert float(camera_roll(Rz)) == pytest.approx(phi, abs=1e-5)
        assert float(camera_roll(swing)) == pytest.approx(0.0, abs=1e-6)
    R = torch.stack([axis_angle_to_matrix(torch.tensor([0.0, 0.0, a])) for a in (0.1, 1.5, 3.1, -1.6, -0.7)])
    assert roll_index(R, 4).tolist() == [0, 1, 2, 3, 0]
    assert roll_index(R, 1).tolist() == [0] * 5


def test_each_hypothesis_is_verified_with_the_roll_nearest_its_own():
    """Geometry alone cannot tell a half turn about the optical axis from the identity on a cloud symmetric under it;
    the appearance can, but only when the query's features are compared at the roll of each hypothesis."""
    from cogpose.geometry.transforms import axis_angle_to_matrix
    from cogpose.matching.hypotheses import score_hypotheses

    g = torch.Generator().manual_seed(0)
    half = torch.rand(50, 3, generator=g) * 40 - 20
    P = torch.cat([half, half * torch.tensor([-1.0, -1.0, 1.0])])  # symmetric under a half turn about z
    P[:, 2] += 400
    partner = torch.cat([torch.arange(50, 100), torch.arange(50)])  # index of each point's half-turned image
    Q = P.clone()
    F_q = torch.nn.functional.normalize(torch.randn(100, 8, generator=g), dim=-1)
    F_rolled = F_q[partner]  # the query described turned half round matches the reference at the partner
    R = torch.stack([torch.eye(3), axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi]))])
    t = torch.stack([torch.zeros(3), (P.mean(0) - R[1] @ P.mean(0))])
    c = torch.ones(100)
    tau = torch.tensor(1.0)
    geo = score_hypotheses(R, t, P, Q, c, c, None, None, tau)
    assert torch.allclose(geo, torch.ones(2), atol=1e-5)  # both poses explain every point
    plain = score_hypotheses(R, t, P, Q, c, c, F_q, F_q, tau)
    assert plain[0] > 0.99 and plain[1] < 0.5  # one set of features: the half turn looks wrong
    rolls = score_hypotheses(R, t, P, Q, c, c, torch.stack([F_q, F_rolled]), F_q, tau)
    assert rolls[0] == pytest.approx(float(plain[0]), abs=1e-6) and rolls[1] > 0.99
