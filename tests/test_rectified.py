"""Normal-rectified patches (cogpose.features.rectified): frames, and foreshortening removed on a tilted plane."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.features.rectified import patch_descriptor, rectified_patches, tangent_frames


def test_tangent_frames_orthonormal_upright_and_degenerate():
    n = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    n = torch.cat([n, torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])])  # one parallel to up, one facing the camera
    e1, e2 = tangent_frames(n)
    for a, b in ((e1, e2), (e1, n), (e2, n)):
        assert (a * b).sum(-1).abs().max() < 1e-5
    torch.testing.assert_close(e1.norm(dim=-1), torch.ones(len(n)))
    torch.testing.assert_close(torch.linalg.cross(e1, e2), n, atol=1e-5, rtol=0)  # right-handed, normal last
    # facing the camera: e2 is image up (-y), e1 image right (+x)
    torch.testing.assert_close(e2[-1], torch.tensor([0.0, -1.0, 0.0]))
    torch.testing.assert_close(e1[-1], torch.tensor([1.0, 0.0, 0.0]))


def _render_plane(R: np.ndarray, c: np.ndarray, K: np.ndarray, hw=(240, 320)) -> np.ndarray:
    """Ray-cast the textured plane z = 0 (world, mm) from a camera at ``c`` with world->camera rotation ``R``."""
    H, W = hw
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1) @ R  # world
    s = -c[2] / rays[..., 2]
    X = c + s[..., None] * rays
    tex = 0.5 + 0.25 * np.sin(X[..., 0] / 3.0) * np.cos(X[..., 1] / 5.0) + 0.25 * np.sin((X[..., 0] + 2 * X[..., 1]) / 7.0)
    return np.repeat((255 * np.clip(tex, 0, 1)).astype(np.uint8)[..., None], 3, -1)


def _look_at(c: np.ndarray) -> np.ndarray:
    """World -> camera rotation of a camera at ``c`` looking at the origin, image up along world +y."""
    z = -c / np.linalg.norm(c)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def test_rectification_removes_the_foreshortening_of_a_tilted_plane():
    """A textured plane seen face-on and from 60 deg: the rectified patches of the same plane points agree
    (normalised cross-correlation near 1), the image-plane patches of the same footprint much less."""
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    a = math.radians(60)
    cams = [np.array([0.0, 0.0, -400.0]), np.array([400 * math.sin(a), 0.0, -400 * math.cos(a)])]
    g = np.random.default_rng(0)
    Xw = np.concatenate([g.uniform(-25, 25, (40, 2)), np.zeros((40, 1))], 1)  # plane points near the centre
    desc = {"tangent": [], "image": []}
    for c in cams:
        R = _look_at(c)
        img = _render_plane(R, c, K)
        p = torch.from_numpy((Xw - c) @ R.T).float()  # camera frame
        n = torch.from_numpy(np.array([0.0, 0.0, -1.0]) @ R.T).float().expand_as(p)  # the plane's normal, to the camera
        for frame in desc:
            desc[frame].append(patch_descriptor(rectified_patches(img, K, p, n, 12.0, 16, frame)))
    ncc = {f: (d[0] * d[1]).sum(-1) for f, d in desc.items()}
    # measured: median 1.00 rectified, 0.36 in the image plane
    assert float(ncc["tangent"].median()) > 0.9, ncc["tangent"].median()
    assert float(ncc["image"].median()) < float(ncc["tangent"].median()) - 0.2, (ncc["image"].median(), ncc["tangent"].median())


def test_rectified_patches_inputs():
    img = np.zeros((20, 30, 3), np.uint8)
    K = np.eye(3)
    p = torch.tensor([[0.0, 0.0, 100.0]])
    assert rectified_patches(img, K, p, torch.tensor([[0.0, 0.0, -1.0]]), 1.0, 8).shape == (1, 3, 8, 8)
    with pytest.raises(InputError, match="frame"):
        rectified_patches(img, K, p, p, 1.0, frame="side")
    with pytest.raises(InputError, match=r"points / normals"):
        rectified_patches(img, K, p, torch.zeros(2, 3), 1.0)
