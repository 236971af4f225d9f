"""The ``ambiguous`` flag (cogpose.inference.ambiguity) and the yardstick's shared-surface table (cogpose.eval.wide)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogpose.errors import InputError
from cogpose.inference.ambiguity import appearance_consensus, assess, pose_evidence

THRESHOLDS = {"min_shared": 0.5, "min_colour": 0.05, "max_runner_up": 0.9, "runner_up_colour": 0.3}


def _cloud(n: int = 400, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([100.0, 60.0, 40.0])


def test_appearance_consensus_finds_the_motion_the_features_agree_on():
    """Features that follow the points: their matches agree on one motion (consensus 1) and on the right pose, not
    on a half turn of the cloud; features unrelated to the other view's agree on no motion."""
    P = _cloud().float()
    F = torch.randn(len(P), 16, generator=torch.Generator().manual_seed(1))
    t = torch.tensor([3.0, -2.0, 1.0])
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
    right = appearance_consensus(torch.eye(3), t, P, P + t, F, F)
    assert right["mutual"] == pytest.approx(1.0) and right["consensus"] == pytest.approx(1.0)
    assert right["consensus_pose"] == pytest.approx(1.0)
    flipped = appearance_consensus(flip, t, P, P + t, F, F)
    assert flipped["consensus"] == pytest.approx(1.0) and flipped["consensus_pose"] < 0.1
    other = torch.randn(len(P), 16, generator=torch.Generator().manual_seed(2))
    none = appearance_consensus(torch.eye(3), t, P, P + t, F, other)
    assert none["consensus"] < 0.2 and none["consensus_pose"] < 0.2
    with pytest.raises(InputError, match="F_p"):
        appearance_consensus(torch.eye(3), t, P, P, F[:10], F)


def test_evidence_of_a_right_and_of_a_wrong_pose():
    """The same cloud under the identity is all shared and its features agree; moved away by more than the overlap
    distance nothing is shared; features unrelated to the points agree no more than chance."""
    P = _cloud()
    F = torch.randn(len(P), 16, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    I, z = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    right = pose_evidence(I, z, P, P, F, F)
    assert right["shared_query"] == pytest.approx(1.0) and right["shared_reference"] == pytest.approx(1.0)
    assert right["agreement"] > 0.5 and right["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    c, s_ = math.cos(math.radians(70.0)), math.sin(math.radians(70.0))
    turned = torch.tensor([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert pose_evidence(turned, z, P, P)["rotation_deg"] == pytest.approx(70.0, abs=1e-6)
    far = pose_evidence(I, torch.tensor([500.0, 0, 0], dtype=torch.float64), P, P, F, F)
    assert far["shared"] == 0.0 and far["agreement"] is None
    shuffled = pose_evidence(I, z, P, P, F, F[torch.randperm(len(F), generator=torch.Generator().manual_seed(2))])
    assert abs(shuffled["agreement"]) < 0.1
    half = pose_evidence(I, z, P, P[P[:, 0] < 50])  # the reference shows half of the query's surface
    assert 0.3 < half["shared_query"] < 0.7 and half["shared_reference"] == pytest.approx(1.0)
    assert half["agreement"] is None and half["colour_agreement"] is None
    C = torch.rand(len(P), 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 255
    same = pose_evidence(I, z, P, P, C_p=C, C_q=C * 0.7 + 20)  # one image darker: the same colours, standardised
    assert same["colour_agreement"] == pytest.approx(1.0)
    other = pose_evidence(I, z, P, P, C_p=C, C_q=C[torch.randperm(len(C), generator=torch.Generator().manual_seed(5))])
    assert abs(other["colour_agreement"]) < 0.1
    with pytest.raises(InputError, match="points"):
        pose_evidence(I, z, P[:, :2], P)


def test_hue_agreement_ignores_shading_and_reports_grey_objects():
    """A light's shading scales a point's three channels alike: under the right pose the hues agree fully where
    the shaded colours do not; shuffled colours agree on neither; a grey object's hues do not vary (its spread is
    ~0), a coloured one's do."""
    P = _cloud()
    I, z = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    g = torch.Generator().manual_seed(6)
    C = 40 + 200 * torch.rand(len(P), 3, generator=g, dtype=torch.float64)
    shade = 0.25 + 0.75 * torch.rand(len(P), 1, generator=g, dtype=torch.float64)  # per point, as n . l would
    lit = pose_evidence(I, z, P, P, C_p=C, C_q=C * shade)
    assert lit["chroma_agreement"] > 0.9 and lit["colour_agreement"] < 0.7
    other = pose_evidence(I, z, P, P, C_p=C, C_q=(C * shade)[torch.randperm(len(C), generator=g)])
    assert abs(other["chroma_agreement"]) < 0.1 and abs(other["colour_agreement"]) < 0.1
    assert lit["chroma_spread"] > 0.07  # the flag's default: coloured enough for its hues to count
    grey = C[:, :1].expand(-1, 3) * shade
    assert pose_evidence(I, z, P, P, C_p=grey, C_q=grey)["chroma_spread"] < 1e-6
    assert pose_evidence(I, z, P, P)["chroma_agreement"] is None  # no colours, no hues


def test_assess_reasons_in_order():
    ok = {"shared": 0.9, "colour_agreement": 0.5}
    one = [{"score": 0.5}]
    assert assess(ok, one, **THRESHOLDS) == (False, None, None)
    assert assess({"shared": 0.2, "colour_agreement": 0.5}, one, **THRESHOLDS)[:2] == (True, "little shared surface")
    flag, reason, _ = assess({"shared": 0.9, "colour_agreement": 0.0}, one, **THRESHOLDS)
    assert flag and "colours" in reason
    close = [{"score": 0.5}, {"score": 0.48}]
    assert assess(ok, close, **THRESHOLDS)[0] is False  # a close runner-up, but the colours settle it
    flag, reason, ru = assess({"shared": 0.9, "colour_agreement": 0.2}, close, **THRESHOLDS)
    assert flag and "distinct pose" in reason and ru == pytest.approx(0.96)
    assert assess({"shared": 0.9, "colour_agreement": 0.2}, [{"score": 0.5}, {"score": 0.2}], **THRESHOLDS)[0] is False
    assert assess({"shared": 0.9, "colour_agreement": None}, one, **THRESHOLDS)[0] is False  # no colours: no such test
    # the second test: a less close runner-up, colours that do not settle it, and feature matches the pose does
    # not explain; off by default
    fair = [{"score": 0.5}, {"score": 0.3}]  # runner-up 0.6: under max_runner_up
    weak = {"shared": 0.9, "colour_agreement": 0.2}
    second = {"consensus_runner_up": 0.5, "consensus_colour": 0.3, "runner_up_consensus": 0.08}
    assert assess({**weak, "consensus_pose": 0.02}, fair, **THRESHOLDS)[0] is False
    flag, reason, _ = assess({**weak, "consensus_pose": 0.02}, fair, **THRESHOLDS, **second)
    assert flag and "distinct pose" in reason
    assert assess({**weak, "consensus_pose": 0.3}, fair, **THRESHOLDS, **second)[0] is False  # the matches settle it
    assert assess(weak, fair, **THRESHOLDS, **second)[0] is True  # no consensus: left open
    assert assess({**weak, "consensus_pose": 0.02}, [{"score": 0.5}, {"score": 0.2}], **THRESHOLDS, **second)[0] is False
    # the close-pose test: a pose that turns the views little, whose feature matches do not support it; off by default
    near = {"shared": 0.9, "colour_agreement": 0.5, "consensus_pose": 0.03, "rotation_deg": 25.0}
    close = {"close_deg": 60.0, "close_consensus": 0.08}
    assert assess(near, one, **THRESHOLDS)[0] is False
    assert assess(near, one, **THRESHOLDS, **close)[:2] == (True, "the feature matches do not support a pose this close")
    assert assess(near, [{"score": 0.5}, {"score": 0.1}], **THRESHOLDS, **close)[0] is True  # with a runner-up too
    assert assess({**near, "rotation_deg": 120.0}, one, **THRESHOLDS, **close)[0] is False  # far apart: expected
    assert assess({**near, "consensus_pose": 0.3}, one, **THRESHOLDS, **close)[0] is False  # the matches support it
    assert assess({**near, "consensus_pose": None}, one, **THRESHOLDS, **close)[0] is False  # no matches: left open
    # the hue test: hues that agree no better than chance, on an object coloured enough for them to count; off by
    # default; the hues, where given, also settle a runner-up in place of the colours
    hues = {"min_chroma": 0.1, "chroma_spread": 0.05}
    flat = {"shared": 0.9, "colour_agreement": 0.5, "chroma_agreement": 0.02, "chroma_spread": 0.2}
    assert assess(flat, one, **THRESHOLDS)[0] is False
    assert assess(flat, one, **THRESHOLDS, **hues)[:2] == (True, "the views' hues do not agree under the pose")
    assert assess({**flat, "chroma_spread": 0.01}, one, **THRESHOLDS, **hues)[0] is False  # a grey object: no test
    assert assess({**flat, "chroma_agreement": 0.4}, one, **THRESHOLDS, **hues)[0] is False
    settled = {"shared": 0.9, "colour_agreement": 0.1, "chroma_agreement": 0.6, "chroma_spread": 0.2}
    rival = [{"score": 0.5}, {"score": 0.48}]
    assert assess(settled, rival, **THRESHOLDS)[0] is False  # the colours would not settle it (0.1 < 0.3), the hues do
    assert assess({**settled, "chroma_agreement": 0.2}, rival, **THRESHOLDS)[0] is True


def test_view_overlap_and_overlap_summary():
    from cogpose.data.views import RGBDView
    from cogpose.eval.wide import overlap_label, overlap_summary, view_overlap

    H, W = 60, 80
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    depth = np.zeros((H, W), np.float32)
    depth[10:50, 10:70] = 400.0
    mask = depth > 0
    rgb = np.zeros((H, W, 3), np.uint8)
    pose = np.eye(4)
    a = RGBDView(rgb, depth, K, mask, pose=pose, name="a")
    assert view_overlap(a, a) == pytest.approx(1.0)
    moved = pose.copy()
    moved[0, 3] = 500.0  # the same image said to be the object 500 mm to the side: nothing shared
    b = RGBDView(rgb, depth, K, mask, pose=moved, name="b")
    assert view_overlap(a, b) == 0.0
    with pytest.raises(InputError, match="GT poses"):
        view_overlap(a, RGBDView(rgb, depth, K, mask, name="c"))
    assert overlap_label(0.05) == "0.0-0.1" and overlap_label(1.0) == "0.6-1.0"
    recs = [{"gt_overlap": 0.05, "rot_err_deg": 170.0, "alt_rot_err_deg": [170.0, 5.0], "ambiguous": True},
            {"gt_overlap": 0.8, "rot_err_deg": 2.0, "ambiguous": False},
            {"gt_overlap": 0.9, "rot_err_deg": 3.0, "ambiguous": True}]
    rows = {r["bin"]: r for r in overlap_summary(recs)}
    assert rows["0.0-0.1"] == {"bin": "0.0-0.1", "pairs": 1, "top1": 0, "topk": 1, "flagged": 1, "solved": 0,
                               "flagged_solved": 0}  # fmt: skip
    assert rows["all"]["solved"] == 2 and rows["all"]["flagged_solved"] == 1 and rows["all"]["pairs"] == 3


# ------------------------------------------------------------------ a textured box, the shipped model
def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]  # fmt: skip


def _box_colours(v: np.ndarray) -> np.ndarray:
    """A box whose shape is symmetric and whose texture is not: stripes on the top, checkers on the bottom, a
    gradient with dots on the sides (one colour per vertex of a finely subdivided mesh)."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    top = np.stack([0.9 * (np.sin(x / 4.0) > 0) + 0.05, 0.2 + 0.6 * (np.sin(y / 9.0) > 0.5), 0.15 + 0 * x], -1)
    chk = ((np.floor(x / 12.0) + np.floor(y / 12.0)) % 2).astype(np.float64)
    bottom = np.stack([0.1 + 0 * x, 0.2 + 0.7 * chk, 0.9 - 0.7 * chk], -1)
    side = np.stack([0.5 + 0.4 * np.sin(z / 7.0), 0.5 + 0.4 * np.cos((x + y) / 11.0), 0.4 + 0 * x], -1)
    out = np.where((z > 24.0)[:, None], top, np.where((z < -24.0)[:, None], bottom, side))
    return out.astype(np.float32)


def _render_box(T_cam_model: np.ndarray, name: str):
    import trimesh

    from cogpose.data.views import RGBDView
    from cogpose.synth.objects import SynthObject, welded_vertex_normals
    from cogpose.synth.renderer import Light, render_scene

    mesh = trimesh.creation.box(extents=(120.0, 80.0, 50.0))
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=3.0)
    obj = SynthObject("box", 1, v.astype(np.float32), f.astype(np.int32), welded_vertex_normals(v, f),
                      colour_kind="vertex", vertex_colours=_box_colours(v))  # fmt: skip
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    out = render_scene([(obj, T_cam_model)], K, 640, 480, Light(np.array([0.2, -0.3, -1.0]) / 1.06, np.ones(3),
                                                                 shadows=False))  # fmt: skip
    mask = out.inst == 0
    rgb = (np.clip(out.rgb, 0, 1) * 255).astype(np.uint8)
    return RGBDView(rgb, np.where(mask, out.depth, 0).astype(np.float32), K, mask, pose=T_cam_model, name=name)


@pytest.fixture(scope="module")
def box_views():
    T_r = np.eye(4)
    # the top and one long side face the camera
    T_r[:3, :3], T_r[:3, 3] = _rot("x", 195.0) @ _rot("z", 12.0), [10.0, -5.0, 450.0]
    T_back = T_r.copy()
    T_back[:3, :3] = T_r[:3, :3] @ _rot("x", 180.0)  # from the other side: the bottom and the other long side
    T_near = T_r.copy()
    T_near[:3, :3] = _rot("y", 25.0) @ T_r[:3, :3]  # the same side, 25 deg about the camera's y axis
    return _render_box(T_r, "reference"), _render_box(T_back, "back"), _render_box(T_near, "near")


def test_box_from_opposite_sides_is_flagged_with_its_flip(box_views):
    """Seen from opposite sides the box's two depth maps are the same and its two sides look different: the views
    share no surface, the estimate is flagged, and the flip (the pose that lays the reference's side onto the
    query's) is among the alternatives; the same side 25 deg apart is solved and not flagged."""
    from cogpose.estimator import PoseEstimator
    from cogpose.eval.wide import symmetric_rotation_error, view_overlap

    ref, back, near = box_views
    assert view_overlap(back, ref) < 0.1 and view_overlap(near, ref) > 0.6
    est = PoseEstimator.from_pretrained()
    res = est.estimate(back, ref)
    print("opposite:", res.ambiguous, res.ambiguity, [a["score"] for a in res.alternatives])
    assert res.ambiguous and res.ambiguity["reason"]
    flip = np.eye(4)  # the same depth map: the identity lays the reference's points onto the query's
    gaps = [symmetric_rotation_error(np.asarray(a["T"])[:3, :3], flip[:3, :3]) for a in res.alternatives]
    assert min(gaps) < 10.0, gaps
    res2 = est.estimate(near, ref)
    print("near:", res2.ambiguous, res2.ambiguity, [a["score"] for a in res2.alternatives])
    T_gt = near.pose @ np.linalg.inv(ref.pose)
    assert symmetric_rotation_error(res2.R, T_gt[:3, :3]) < 10.0
    assert not res2.ambiguous, res2.ambiguity


def test_opposite_view_pairs_share_little_surface():
    """The calibration pairs: seen from opposite sides a procedural object's views share little surface and are
    180 deg apart; its near twin shares most of it."""
    from cogpose.eval.opposite import opposite_view_pairs, procedural_objects
    from cogpose.eval.wide import view_overlap

    objs = procedural_objects(2)
    assert len(objs) == 2 and all(sym is None for _, sym, _ in objs)
    pairs = opposite_view_pairs(objects=objs, per_object=1, seed=0)
    kinds = {p["kind"] for p in pairs}
    assert kinds == {"opposite", "near"}, kinds
    for p in pairs:
        ov = view_overlap(p["query"], p["reference"])
        if p["kind"] == "opposite":
            assert p["rotation_deg"] > 170 and ov < 0.3, (p["id"], p["rotation_deg"], ov)
        else:
            assert ov > 0.5, (p["id"], ov)
        assert p["query"].pose is not None and p["bin"] in ("0-30", "30-60", "60-90", "90-120", "120-180")
