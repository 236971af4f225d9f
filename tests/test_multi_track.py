"""Several references (cogpose.multiref, `cogpose estimate --reference R1 --reference R2`) and sequences
(cogpose.track, `cogpose track`), on views of a procedural object rendered by the package's renderer
(cogpose.synth.multiview).

Pose accuracy is checked with the shipped checkpoint at 256 / 64 points (about 0.3 s per pair on one core); the
command-line plumbing with a tiny untrained checkpoint. Everything skips without open3d (the renderer) or the
shipped checkpoint / backbone weights.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cogpose.cli import main
from cogpose.errors import InputError

pytest.importorskip("open3d")
pytestmark = pytest.mark.usefixtures("one_thread")

from cogpose.synth.multiview import camera_path, orbit_camera, render_view, table_scene, write_views  # noqa: E402


def _errors(T_est, T_true):
    from cogpose.geometry.transforms import pose_errors

    return tuple(map(float, pose_errors(T_est, T_true)))


# --------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def scene():
    return table_scene(2)


@pytest.fixture(scope="module")
def views(scene):
    """A query, two good references, one seen from the far side and one of another object (its own frame)."""
    other = table_scene(5)
    q = render_view(scene, orbit_camera(scene, -60, 40), "query", 0)
    refs = [
        render_view(scene, orbit_camera(scene, -30, 45), "good_a", 1),
        render_view(other, orbit_camera(other, -60, 40), "other_object", 2),
        render_view(scene, orbit_camera(scene, -100, 35), "good_b", 3),
        render_view(scene, orbit_camera(scene, 120, 40), "far_side", 4),
    ]
    return q, refs


@pytest.fixture(scope="module")
def estimator():
    from cogpose.errors import CheckpointError, DependencyError
    from cogpose.estimator import PoseEstimator

    try:
        return PoseEstimator.from_pretrained(device="cpu", n_fine=256, n_coarse=64)
    except (CheckpointError, DependencyError) as exc:
        pytest.skip(f"shipped checkpoint or backbone weights not available: {exc}")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from cogpose.estimator import save_checkpoint
    from cogpose.model import COG, make_conf, small_conf

    torch.manual_seed(0)
    model = COG(make_conf({"feat_dim": 0}, small_conf))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", model, backbone="none")


# --------------------------------------------------------------------------------------------- several references
def test_estimate_multi_picks_a_good_reference(estimator, views):
    q, refs = views
    m = estimator.estimate_multi(q, refs)
    assert m.winner in (0, 2), m.reason
    rot, tr = _errors(m.T_query_model, q.pose)
    assert rot < 3.0 and tr < 5.0, (rot, tr)
    scores = [r.score for r in m.references]
    assert m.score == max(scores) and all(scores[i] < 0.5 * m.score for i in (1, 3)), scores
    # the object pose is the winner's pair result composed with its reference pose
    w = m.references[m.winner]
    np.testing.assert_allclose(m.T_query_model, w.result.T @ refs[m.winner].pose, atol=1e-9)
    assert "highest score" in m.reason and w.name in ("good_a", "good_b") and not m.fused
    doc = json.loads(json.dumps(m.to_json()))
    assert doc["winner"] == m.winner and len(doc["references"]) == 4
    assert doc["references"][m.winner]["agrees_with_winner"] and not doc["references"][3]["agrees_with_winner"]


def test_estimate_multi_fuse_and_errors(estimator, views):
    from cogpose.multiref import fuse_poses

    q, refs = views
    good = [refs[0], refs[2]]
    m = estimator.estimate_multi(q, good + [refs[3]], fuse=True)
    assert m.fused and m.n_fused == 2 and "fused" in m.reason
    assert [r.fused for r in m.references] == [True, True, False]
    rot, tr = _errors(m.T_query_model, q.pose)
    assert rot < 3.0 and tr < 5.0, (rot, tr)
    R = m.T_query_model[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # fuse_poses: equal weights of a pose and itself give it back; weights pull towards the heavier pose
    T = m.T_query_model
    np.testing.assert_allclose(fuse_poses([T, T], [0.3, 0.7]), T, atol=1e-9)
    T2 = T.copy()
    T2[:3, 3] += [10.0, 0.0, 0.0]
    assert abs(fuse_poses([T, T2], [1.0, 3.0])[0, 3] - (T[0, 3] + 7.5)) < 1e-9
    # a reference without object pose / with a pose in metres is an error naming it
    nopose = render_view(table_scene(2), orbit_camera(table_scene(2), -30, 45), "nopose", 1)
    nopose.pose = None
    with pytest.raises(InputError, match="nopose.*object pose"):
        estimator.estimate_multi(q, [refs[0], nopose])
    metres = render_view(table_scene(2), orbit_camera(table_scene(2), -30, 45), "metres", 1)
    metres.pose = metres.pose.copy()
    metres.pose[:3, 3] /= 1000.0
    with pytest.raises(InputError, match="must be in mm"):
        estimator.estimate_multi(q, [refs[0], metres])
    with pytest.raises(InputError, match="at least one"):
        estimator.estimate_multi(q, [])


def test_reference_pose_file_forms(tmp_path, views):
    """reference_pose.json: {"T_cam_model": 4x4}, {"R", "t"} and BOP keys load alike; bad files name the file."""
    from cogpose.data.views import RGBDView

    _, refs = views
    folder = refs[0].to_folder(tmp_path / "ref")
    T = refs[0].pose
    for doc in ({"R": T[:3, :3].tolist(), "t": T[:3, 3].tolist()},
                {"cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": T[:3, 3].tolist()}):
        (folder / "reference_pose.json").write_text(json.dumps(doc))
        np.testing.assert_allclose(RGBDView.from_folder(folder).pose, T, atol=1e-12)
    (folder / "reference_pose.json").write_text(json.dumps({"R": T[:3, :3].tolist()}))
    with pytest.raises(InputError, match=r"reference_pose\.json.*T_cam_model"):
        RGBDView.from_folder(folder)


def test_estimate_cli_several_references(capsys, tmp_path, views, tiny_checkpoint):
    """`cogpose estimate` with 3 references: JSON fields, winner = best score, object pose = T_q_r @ T_r_model;
    a reference failing the pair checks is skipped; clear errors for missing / extra inputs."""
    q, refs = views
    qd = q.to_folder(tmp_path / "query")
    rd = [refs[i].to_folder(tmp_path / f"ref{i}") for i in (0, 2, 3)]
    # a reference 5x the query's size fails check_pair's scale test: skipped with a warning, not fatal
    big = refs[0].to_folder(tmp_path / "big")
    cam = json.loads((big / "camera.json").read_text())
    cam["depth_scale"] *= 5
    (big / "camera.json").write_text(json.dumps(cam))
    pose = json.loads((big / "reference_pose.json").read_text())
    pose["T_cam_model"][2][3] *= 5
    (big / "reference_pose.json").write_text(json.dumps(pose))
    out = tmp_path / "multi.json"
    argv = ["estimate", "--query", str(qd), "--checkpoint", str(tiny_checkpoint), "--device", "cpu", "--out", str(out)]
    for d in rd + [big]:
        argv += ["--reference", str(d)]
    assert main(argv + ["--vis", str(tmp_path / "multi.png")]) == 0
    cap = capsys.readouterr()
    assert "skipped" in cap.err and "winner" in cap.out
    doc = json.loads(out.read_text())
    assert len(doc["per_reference"]) == 3 and len(doc["skipped"]) == 1 and doc["skipped"][0]["reference"] == str(big)
    scores = [r["score"] for r in doc["per_reference"]]
    w = doc["winner"]["index"]
    assert scores[w] == max(scores) == doc["score"] and doc["winner"]["reference"] == str(rd[w])
    T_r_model = np.asarray(json.loads((rd[w] / "reference_pose.json").read_text())["T_cam_model"])
    np.testing.assert_allclose(np.asarray(doc["object_pose"]["T_cam_model"]),
                               np.asarray(doc["T_query_reference"]) @ T_r_model, atol=1e-6)
    assert "rotation_error_deg" in doc["ground_truth"] and "rotation_error_deg" in doc["per_reference"][0]
    assert (tmp_path / "multi.png").is_file() and doc["reason"].startswith("highest score")

    from test_cli_user import _err

    (rd[1] / "reference_pose.json").unlink()
    _err(capsys, argv, str(rd[1] / "reference_pose.json"), "not found")
    rd[1].joinpath("reference_pose.json").write_text(json.dumps({"R": [[1, 0, 0], [0, 1, 0]], "t": [0, 0, 400]}))
    _err(capsys, argv, str(rd[1] / "reference_pose.json"), "3x3")
    _err(capsys, argv[:-2] + ["--reference-pose", str(rd[0] / "reference_pose.json")], "--reference-pose", "one --reference")


# --------------------------------------------------------------------------------------------- from an initial pose
def test_refine_from_initial_pose(estimator, views):
    """refine(): fine phase from a perturbed pose (15 deg about the object, 15 mm) converges; no coarse phase ran."""
    from cogpose.demo_scene import _axis_angle

    q, refs = views
    r = refs[0]
    T_gt = q.pose @ np.linalg.inv(r.pose)
    c = q.points()[0].mean(0)
    P = np.eye(4)
    P[:3, :3] = _axis_angle(np.array([1.0, 2.0, 0.5]), np.deg2rad(15.0))
    P[:3, 3] = c - P[:3, :3] @ c + [15.0, 0.0, 0.0]
    res = estimator.refine(q, r, P @ T_gt)
    rot, tr = _errors(res.T @ r.pose, q.pose)
    assert rot < 3.0 and tr < 5.0, (rot, tr)
    assert res.extra["start"] == "init" and res.extra["hypothesis"].split("+")[0] in ("network", "init")
    assert res.extra["n_hypotheses"] == 2 and 0 <= res.score <= 1
    assert estimator.estimate(q, r).extra["start"] == "coarse"
    with pytest.raises(InputError, match="T_init"):
        estimator.refine(q, r, np.eye(3))


def test_model_forward_from_init():
    """COG.forward(init=...) skips the coarse phase; starting at the true pose, a zero-increment fine phase
    (an untrained model still runs) returns finite poses in input units."""
    from cogpose.data.sampling import make_pair_sample
    from cogpose.model import COG
    from tiny_model import TINY

    scene = table_scene(2, width=160, height=120)
    q = render_view(scene, orbit_camera(scene, -60, 40), "q", 0, noise=False)
    r = render_view(scene, orbit_camera(scene, -40, 40), "r", 1, noise=False)
    torch.manual_seed(0)
    model = COG({**TINY, "feat_dim": 0}).eval()
    s = make_pair_sample(q, r, 128, 32, 64, generator=torch.Generator().manual_seed(0))
    batch = {k: v[None] for k, v in s.items() if torch.is_tensor(v)}
    T_rq = torch.from_numpy(r.pose @ np.linalg.inv(q.pose)).float()
    with torch.no_grad():
        out = model(batch, refine_iters=2, init=(T_rq[None, :3, :3], T_rq[None, :3, 3]))
    assert out["coarse"] is None and len(out["fine"]) == 2
    assert torch.isfinite(out["R"]).all() and torch.isfinite(out["t"]).all() and out["t"].shape == (1, 3)
    with pytest.raises(ValueError, match="at least one fine pass"):
        model(batch, refine_iters=0, init=(T_rq[None, :3, :3], T_rq[None, :3, 3]))


# --------------------------------------------------------------------------------------------- sequences
@pytest.fixture(scope="module")
def sequence(scene):
    frames = [render_view(scene, T, f"frame{i}", 10 + i) for i, T in enumerate(camera_path(scene, 6, step_deg=5.0))]
    reference = render_view(scene, orbit_camera(scene, -30, 45), "reference", 99)
    return frames, reference


def test_track_sequence_close_to_gt_and_reinit(estimator, sequence):
    frames, reference = sequence
    seen, starts = [], []
    res = estimator.track(frames, reference, on_frame=lambda v, fe: (seen.append(v.name), starts.append(fe.result.extra["start"])))
    assert seen == [f.name for f in frames]
    assert all(f.result is None and f.hypothesis for f in res.frames)  # not kept: memory stays flat on long videos
    assert [f.mode for f in res.frames] == ["init"] + ["track"] * 5
    for f in res.frames:
        assert f.rotation_error_deg < 3.0 and f.translation_error_mm < 5.0, (f.index, f.rotation_error_deg, f.translation_error_mm)
        np.testing.assert_allclose(f.T_query_model, f.T_query_reference @ reference.pose, atol=1e-9)
    assert all(s == "init" for s in starts[1:])
    s = res.summary()
    assert s["frames"] == 6 and s["fps"] > 0 and s["n_reinit"] == 0 and s["max_rotation_error_deg"] < 3.0
    # threshold 1.0: every tracked frame is re-estimated from scratch, and stays right
    forced = estimator.track(frames[:3], reference, reinit_score=1.0, keep_results=True)
    assert all(f.result is not None and f.result.extra["hypothesis"] == f.hypothesis for f in forced.frames)
    assert [f.mode for f in forced.frames] == ["init", "reinit", "reinit"]
    assert all(f.tracked_score is not None and f.reinit_won is not None for f in forced.frames[1:])
    assert all(f.score >= f.tracked_score for f in forced.frames[1:])
    assert max(f.rotation_error_deg for f in forced.frames) < 3.0


def test_track_cli_frames_folder(capsys, tmp_path, sequence, tiny_checkpoint):
    """`cogpose track --frames`: JSON lines, summary with fps, BOP CSV, GIF (tiny model: plumbing only)."""
    from PIL import Image

    from cogpose.eval.results_io import read_results

    frames, reference = sequence
    write_views(frames[:4], tmp_path / "frames")
    ref = reference.to_folder(tmp_path / "ref")
    out = tmp_path / "track"
    argv = ["track", "--frames", str(tmp_path / "frames"), "--reference", str(ref), "--out", str(out),
            "--checkpoint", str(tiny_checkpoint), "--device", "cpu", "--no-progress"]
    assert main(argv + ["--reinit-score", "1.0", "--obj-id", "7"]) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "re-initialised 3" in printed
    lines = [json.loads(l) for l in (out / "poses.jsonl").read_text().splitlines()]
    assert [l["mode"] for l in lines] == ["init", "reinit", "reinit", "reinit"]
    assert [l["im_id"] for l in lines] == [0, 1, 2, 3] and all("rotation_error_deg" in l for l in lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["fps"] > 0 and summary["n_reinit"] == 3
    rows = read_results(out / "poses.csv")
    assert [(e.im_id, e.obj_id) for e in rows] == [(i, 7) for i in range(4)]
    np.testing.assert_allclose(rows[2].R, np.asarray(lines[2]["T_query_model"])[:3, :3], atol=1e-9)
    with Image.open(out / "overlay.gif") as gif:
        assert gif.n_frames == 4

    # a reference without reference_pose.json: camera-to-camera poses only, no CSV
    write_views(frames[:2], tmp_path / "two")
    (ref / "reference_pose.json").unlink()
    assert main(["track", "--frames", str(tmp_path / "two"), "--reference", str(ref), "--out", str(tmp_path / "np"),
                 "--checkpoint", str(tiny_checkpoint), "--device", "cpu", "--no-progress", "--no-gif"]) == 0
    assert "no BOP CSV" in capsys.readouterr().out and not (tmp_path / "np" / "poses.csv").exists()
    assert json.loads((tmp_path / "np" / "poses.jsonl").read_text().splitlines()[1])["T_query_model"] is None

    from test_cli_user import _err

    _err(capsys, argv[:2] + [str(tmp_path / "nothing")] + argv[3:], "nothing", "not found")
    _err(capsys, ["track", "--bop-scene", str(tmp_path), "--reference", str(ref), "--out", str(out)], "--obj-id")


@pytest.mark.data
def test_track_cli_bop_scene(capsys, tmp_path, ycbv_root, tiny_checkpoint):
    """`cogpose track --bop-scene`: one row per image of the object, the toolkit's CSV name (tiny model)."""
    from cogpose.data.bop import BopDataset
    from cogpose.eval.results_io import read_results

    ds = BopDataset(ycbv_root)
    inst = ds.instances(obj_id=5)
    ref = ds.view(inst[0].scene_id, inst[0].im_id, inst[0].gt_id).to_folder(tmp_path / "ref")
    scene = [i for i in inst if i.scene_id != inst[0].scene_id][0].scene_id
    out = tmp_path / "track"
    assert main(["track", "--bop-scene", str(ds.scene_dir(scene)), "--obj-id", "5", "--reference", str(ref),
                 "--out", str(out), "--checkpoint", str(tiny_checkpoint), "--device", "cpu", "--no-progress",
                 "--no-gif"]) == 0
    rows = read_results(out / "cogtrack_ycbv-test.csv")
    ims = sorted(i.im_id for i in inst if i.scene_id == scene)
    assert [(e.scene_id, e.im_id, e.obj_id) for e in rows] == [(scene, im, 5) for im in ims]
    assert not (out / "overlay.gif").exists()
    assert "object pose error vs GT" in capsys.readouterr().out
