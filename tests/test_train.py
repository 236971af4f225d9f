"""The training engine: config loading, LR schedule, deterministic data streams, a real single-process
run of a tiny COG on `cogpose synth` shards with validation, metrics, TensorBoard and the curves PNG."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from cogpose.errors import InputError

REPO = Path(__file__).resolve().parents[1]
CPU_CONFIG = REPO / "configs" / "train_cpu_small.yaml"

#: overrides that shrink configs/train_cpu_small.yaml to a few-second run (geometry-only backbone, 64 points)
TINY = [
    "backbone.name=none",
    "data.num_workers=0",
    "data.reader={n_fine: 64, n_coarse: 16, image_size: 112, pair_buffer: 0}",
    "model.hidden_dim=16",
    "model.embedding.dim=16",
    "model.local_k=8",
    "model.coarse.num_blocks=1",
    "model.fine.num_blocks=1",
    "model.semantic.dim=8",
    "train.threads=1",
    "train.batch_size=2",
    "train.progress=false",
    "train.warmup_steps=2",
]


def _make_shards(root: Path, name: str, num_images: int, seed: int) -> Path:
    out = root / name
    if (out / ".complete").is_file():
        return out
    from cogpose.synth.writer import SynthConfig, generate

    generate(
        SynthConfig(out=str(out), num_images=num_images, views_per_object=4, images_per_shard=num_images // 2,
                    width=320, height=240, seed=seed),
        progress=False,
    )
    (out / ".complete").write_text("ok")
    return out


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory) -> dict[str, Path]:
    """Two small `cogpose synth` shard sets (procedural objects): train (16 images, 2 shards) and val (8 images)."""
    base = tmp_path_factory.getbasetemp() / "cogpose_train_shards"
    base.mkdir(exist_ok=True)
    return {"train": _make_shards(base, "train", 16, 0), "val": _make_shards(base, "val", 8, 1)}


def tiny_config(shards: dict[str, Path], run_dir: Path, *extra: str) -> dict:
    from cogpose.train.trainer import load_run_config

    cfg = load_run_config(
        CPU_CONFIG,
        TINY + [f"data.train=[{shards['train']}]", f"data.val=[{shards['val']}]", f"run.dir={run_dir}", *extra],
    )
    return cfg


# ----------------------------------------------------------------------------------------------- configs
def test_all_configs_load_and_ablation_deltas_apply():
    from cogpose.train.trainer import load_run_config

    paper = load_run_config(REPO / "configs" / "train_unsupervised.yaml")
    assert paper["train"]["lr"] == 1e-4 and paper["train"]["batch_size"] == 32 and paper["train"]["epochs"] == 3
    assert paper["loss"]["supervised"] is False
    assert (paper["loss"]["gamma_cycl"], paper["loss"]["gamma_pose"], paper["loss"]["gamma_sem"],
            paper["loss"]["gamma_conf"]) == (0.5, 1.0, 1.0, 10.0)
    assert paper["model"]["matching"]["sinkhorn_iters"] == 2 and paper["model"]["matching"]["mode"] == "confidence_ot"
    sup = load_run_config(REPO / "configs" / "train_supervised.yaml")
    assert sup["loss"]["supervised"] is True and sup["train"] == paper["train"]
    abl = sorted((REPO / "configs" / "ablations").glob("*.yaml"))
    seen = set()
    for p in abl:
        cfg = load_run_config([CPU_CONFIG, p])
        m, lo = cfg["model"]["matching"], cfg["loss"]
        seen.add((m["mode"], lo["use_sem"], lo["use_cycl"], m["sinkhorn_iters"], m["semantic_prior"]))
        assert cfg["train"]["device"] == "cpu"  # a delta keeps the base config
    modes = {s[0] for s in seen}
    assert modes == {"argmax", "softmax", "uniform_ot", "confidence_ot", "dustbin_ot"}
    for mode in ("argmax", "softmax", "uniform_ot", "confidence_ot"):  # Tab. 4: all four loss combinations
        assert {(s[1], s[2]) for s in seen if s[0] == mode and s[3] == 2 and s[4]} == {
            (False, False), (False, True), (True, False), (True, True)}
    tab5 = {(s[3], s[4]) for s in seen if s[0] == "confidence_ot" and s[1] and s[2]}
    assert tab5 == {(i, p) for i in (1, 2, 4, 8) for p in (True, False)}


def test_every_training_recipe_loads_and_names_files_that_exist():
    """Each ``configs/train_*.yaml`` validates (no unknown key after its ``base:`` chain), and the weights files its
    backbone section names are in the repository (a recipe that names a missing file fails at its first step)."""
    from cogpose.train.trainer import load_run_config

    recipes = sorted((REPO / "configs").glob("train_*.yaml"))
    assert len(recipes) >= 20
    for path in recipes:
        backbone = load_run_config(path)["backbone"]
        for key in ("finetuned", "point_descriptor"):
            if backbone.get(key):
                assert (REPO / backbone[key]).is_file(), f"{path.name}: backbone.{key} {backbone[key]} not found"


def test_config_rejects_unknown_keys(tmp_path):
    from cogpose.train.trainer import load_run_config

    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  learning_rate: 0.1\n")
    with pytest.raises(InputError, match="train.learning_rate"):
        load_run_config([CPU_CONFIG, bad])
    with pytest.raises(InputError, match="unknown key"):
        load_run_config(CPU_CONFIG, ["train.lr_typo=1"])


# ----------------------------------------------------------------------------------------------- schedule
def test_lr_schedule_warmup_cosine():
    from cogpose.train.trainer import LRSchedule

    s = LRSchedule("cosine", total=110, warmup=10, warmup_start=0.0, min_ratio=0.1)
    assert s(0) == 0.0 and s(5) == pytest.approx(0.5) and s(10) == pytest.approx(1.0)
    assert s(60) == pytest.approx(0.55)  # half-way through the cosine
    assert s(110) == pytest.approx(0.1) and s(500) == pytest.approx(0.1)
    vals = [s(i) for i in range(10, 111)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))
    assert LRSchedule("constant", 10, 0)(7) == 1.0
    assert LRSchedule("linear", 10, 0, min_ratio=0.0)(5) == pytest.approx(0.5)
    with pytest.raises(InputError):
        LRSchedule("exp", 10)


def test_precision_resolution():
    from cogpose.train.trainer import resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16"
    with pytest.raises(InputError, match="fp16 needs a CUDA"):
        resolve_precision("fp16", cpu)
    with pytest.raises(InputError):
        resolve_precision("int8", cpu)


# ----------------------------------------------------------------------------------------------- data
def test_stream_seed_distinct_and_stable():
    from cogpose.train.data import stream_seed

    seeds = {stream_seed(0, e, r) for e in range(5) for r in range(4)}
    assert len(seeds) == 20
    assert stream_seed(3, 1, 2) == stream_seed(3, 1, 2)
    assert all(0 <= s < 2**63 for s in seeds)


def test_rng_sandbox_isolates_global_state():
    from cogpose.train.data import RNGSandbox

    def draws():
        while True:
            yield (random.random(), float(np.random.rand()), float(torch.rand(())))

    torch.manual_seed(123)
    ref = torch.rand(3)
    torch.manual_seed(123)
    a = RNGSandbox(draws(), seed=7)
    first = [next(a) for _ in range(3)]
    assert torch.equal(torch.rand(3), ref)  # the global stream did not move
    b = RNGSandbox(draws(), seed=7)
    assert [next(b) for _ in range(3)] == first  # the data stream is a function of its seed


def test_parse_sources_and_mixing(tmp_path):
    from cogpose.train.data import MixedPairs, parse_sources

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    src = parse_sources([str(a), {"path": str(b), "weight": 3, "fraction": 0.5}])
    assert [s["weight"] for s in src] == [1.0, 3.0] and src[1]["fraction"] == 0.5
    with pytest.raises(InputError, match="does not exist"):
        parse_sources([str(tmp_path / "missing")])
    with pytest.raises(InputError, match="weight"):
        parse_sources([{"path": str(a), "weight": 0}])

    class Seq(torch.utils.data.IterableDataset):
        def __init__(self, tag, n):
            self.tag, self.n = tag, n

        def __iter__(self):
            return iter([(self.tag, i) for i in range(self.n)])

    mix = list(MixedPairs([Seq("a", 400), Seq("b", 400)], [1.0, 3.0], seed=0, stop="first"))
    frac_b = sum(t == "b" for t, _ in mix) / len(mix)
    assert 0.65 < frac_b < 0.85  # ~3:1 while both sources last
    every = list(MixedPairs([Seq("a", 5), Seq("b", 50)], [1.0, 1.0], seed=0, stop="all"))
    assert sorted(every) == sorted([("a", i) for i in range(5)] + [("b", i) for i in range(50)])
    assert list(MixedPairs([Seq("a", 5), Seq("b", 50)], [1.0, 1.0], seed=0)) == every  # deterministic


def test_pair_stream_resume_skip_is_exact(tiny_shards):
    """Skipping k batches of a re-created epoch stream gives exactly the batches the first pass saw after k."""
    from cogpose.train.data import PairStream

    from itertools import islice

    cfg = {"train": [str(tiny_shards["train"])], "num_workers": 0,
           "reader": {"n_fine": 32, "n_coarse": 8, "image_size": 56, "pair_buffer": 4}}
    s = PairStream(cfg, "train", batch_size=2, seed=5)
    full = list(islice(s.epoch_batches(1), 7))
    assert len(full) == 7
    rest = list(islice(PairStream(cfg, "train", batch_size=2, seed=5).epoch_batches(1, skip=4), 3))
    assert len(rest) == 3
    for x, y in zip(full[4:], rest):
        assert torch.equal(x["q_points"], y["q_points"]) and torch.equal(x["T_q_r"], y["T_q_r"])
    other = list(islice(s.epoch_batches(2), 3))
    assert not all(torch.equal(x["q_points"], y["q_points"]) for x, y in zip(full, other))  # epochs differ


def test_pair_stream_splits_ranks(tiny_shards):
    from cogpose.train.data import PairStream

    cfg = {"train": [str(tiny_shards["train"])], "num_workers": 0, "shuffle": False,
           "reader": {"n_fine": 32, "n_coarse": 8, "image_size": 56, "pair_buffer": 0}}
    keys = []
    for rank in (0, 1):
        s = PairStream(cfg, "train", batch_size=1, rank=rank, world_size=2, seed=0)
        keys.append({tuple(b["q_points"][0, 0].tolist()) for b in s.epoch_batches(0)})
    assert keys[0] and keys[1] and not (keys[0] & keys[1])


def test_missing_train_data_is_a_clear_error():
    from cogpose.train.data import PairStream

    with pytest.raises(InputError, match="data.train"):
        PairStream({"train": []}, "train", 2)


# ----------------------------------------------------------------------------------------------- a real run
def test_single_process_run_logs_validates_and_plots(tiny_shards, tmp_path):
    from cogpose.train.logging import read_metrics
    from cogpose.train.plots import plot_training
    from cogpose.train.trainer import train

    run = tmp_path / "run"
    cfg = tiny_config(tiny_shards, run, "train.max_steps=20", "train.ckpt_every=10", "train.val_every=10",
                      "train.val_pairs=6", "train.val_batch_size=3", "train.lr=1e-3")
    summary = train(cfg, run)
    assert summary["step"] == 20 and not summary["interrupted"]
    m = read_metrics(run / "metrics.csv")
    assert m["step"] == list(range(1, 21))
    for key in ("loss", "coarse/cycl", "coarse/pose", "coarse/conf", "fine/pose", "fine/ENT",
                "fine/delta_marginal", "fine/mean_conf", "rot_err_deg", "trans_err_mm", "lr", "grad_norm"):
        assert key in m, key
        assert all(math.isfinite(v) for v in m[key]), key
    assert max(m["epoch"]) >= 1  # 17 batches per epoch: the run crossed an epoch boundary
    assert m["lr"][0] < m["lr"][2]  # warmup
    assert max(m["grad_norm"]) > 0
    v = read_metrics(run / "val_metrics.csv")
    assert v["step"] == [10, 20] and v["n_pairs"] == [6.0, 6.0]
    for key in ("median_rot_deg", "median_trans_mm", "acc_5deg", "acc_10deg", "acc_15deg"):
        assert all(math.isfinite(x) for x in v[key])
    assert 0.0 <= v["acc_15deg"][-1] <= 1.0 and v["acc_5deg"][-1] <= v["acc_10deg"][-1] <= v["acc_15deg"][-1]
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert (run / "checkpoints" / "last.pt").is_file()
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    assert ck["step"] == 20 and ck["config"]["model"]["hidden_dim"] == 16
    assert set(ck) >= {"model", "optimizer", "scheduler", "rng", "data", "step"}
    png = plot_training(run)
    assert png.is_file() and png.stat().st_size > 10_000
    from PIL import Image

    assert Image.open(png).size[0] > 400
    cfg_saved = json.loads((run / "config.json").read_text())
    assert cfg_saved["train"]["max_steps"] == 20


def test_validate_reusable_with_identity_baseline(tiny_shards):
    from cogpose.train.data import PairStream
    from cogpose.train.validate import evaluate_pose_fn, identity_pose_fn

    cfg = {"val": [str(tiny_shards["val"])], "num_workers": 0,
           "reader": {"n_fine": 64, "n_coarse": 16, "image_size": 56, "pair_buffer": 0}}
    stream = PairStream(cfg, "val", batch_size=4)
    summary, per_pair = evaluate_pose_fn(identity_pose_fn, stream.epoch_batches(0), max_pairs=8)
    assert summary["n_pairs"] == 8 == len(per_pair["rot_deg"])

    # the exact GT pose gives zero error; errors are those of T_q_r
    def oracle(batch):
        T = batch["T_q_r"].double()
        return T[:, :3, :3], T[:, :3, 3]

    s2, _ = evaluate_pose_fn(oracle, stream.epoch_batches(0), max_pairs=8)
    assert s2["median_rot_deg"] < 0.05 and s2["median_trans_mm"] < 1e-3 and s2["acc_5deg"] == 1.0
    assert summary["median_rot_deg"] > s2["median_rot_deg"]


def test_pose_errors_and_summary():
    from cogpose.geometry.transforms import make_transform, random_rotation
    from cogpose.geometry.transforms import invert_rt, make_transform, pose_errors
    from cogpose.train.validate import summarize_errors

    g = torch.Generator().manual_seed(0)
    R = random_rotation(4, generator=g, dtype=torch.float64)
    t = torch.randn(4, 3, dtype=torch.float64, generator=g) * 100
    T = make_transform(R, t)
    # predicted query->reference = exact inverse of T_q_r
    R_rq = R.transpose(-1, -2)
    t_rq = -(R_rq @ t.unsqueeze(-1)).squeeze(-1)
    rot, trans = pose_errors(make_transform(*invert_rt(R_rq, t_rq)), T)
    assert float(rot.max()) < 1e-5 and float(trans.max()) < 1e-8
    s = summarize_errors([1.0, 7.0, 12.0, 30.0, float("nan")], [1, 2, 3, 4, 5])
    assert s["acc_5deg"] == 0.2 and s["acc_10deg"] == 0.4 and s["acc_15deg"] == 0.6 and s["median_rot_deg"] == 12.0


def test_plot_training_errors(tmp_path):
    from cogpose.train.plots import plot_training

    with pytest.raises(InputError, match="metrics.csv"):
        plot_training(tmp_path)


def _fake_run(folder: Path, steps: int, slope: float, with_inliers: bool = True) -> Path:
    folder.mkdir(parents=True)
    cols = "step,loss,inlier_ratio" if with_inliers else "step,loss"
    rows = [f"{i},{10.0 - slope * i}" + (f",{0.3 + slope * i / 100}" if with_inliers else "") for i in range(1, steps + 1)]
    (folder / "metrics.csv").write_text(cols + "\n" + "\n".join(rows) + "\n")
    return folder


def test_compare_training_overlays_runs(tmp_path):
    from PIL import Image

    from cogpose.train.plots import compare_training

    a = _fake_run(tmp_path / "a", 120, 0.05)
    b = _fake_run(tmp_path / "b", 60, 0.01, with_inliers=False)  # a run without a key is left out of its panel
    png = compare_training([a, b], tmp_path / "cmp.png", labels=["fast", "slow"])
    assert png.is_file() and Image.open(png).size[0] > 400
    png2 = compare_training([a, b], tmp_path / "cmp2.png", keys=["loss"], smooth=1)
    assert png2.is_file()
    with pytest.raises(InputError, match="at least two runs"):
        compare_training([a], tmp_path / "x.png")
    with pytest.raises(InputError, match="^labels: 1 labels for 2 runs"):
        compare_training([a, b], tmp_path / "x.png", labels=["one"])
    with pytest.raises(InputError, match="^keys: nope logged by none"):
        compare_training([a, b], tmp_path / "x.png", keys=["loss", "nope"])
    with pytest.raises(InputError, match="no metrics.csv"):
        compare_training([a, tmp_path], tmp_path / "x.png")


def test_cli_plot_training_compare(tmp_path, capsys):
    from cogpose.cli import main

    a, b = _fake_run(tmp_path / "a", 30, 0.1), _fake_run(tmp_path / "b", 30, 0.2)
    assert main(["plot-training", str(a), str(b), "--out", str(tmp_path / "c.png"), "--labels", "A,B"]) == 0
    assert (tmp_path / "c.png").is_file()
    assert main(["plot-training", str(a), str(b)]) == 2  # no folder owns a comparison: --out is required
    assert "--out: required" in capsys.readouterr().err
    assert main(["plot-training", str(a), "--labels", "A"]) == 2


def test_cli_train_and_plot(tiny_shards, tmp_path, capsys):
    from cogpose.cli import main

    run = tmp_path / "cli_run"
    args = ["train", "--config", str(CPU_CONFIG), "--run-dir", str(run), *TINY,
            f"data.train=[{tiny_shards['train']}]", "data.val=[]", "train.max_steps=3", "train.ckpt_every=0"]
    assert main(args) == 0
    assert "step 3/3" in capsys.readouterr().out
    assert main(["plot-training", str(run), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").is_file()
    assert main(["train", "--config", str(CPU_CONFIG), "train.nope=1"]) == 2


def test_export_for_inference_loads_in_the_estimator(tiny_shards, tmp_path):
    from cogpose.estimator import PoseEstimator
    from cogpose.train.checkpoint import export_for_inference
    from cogpose.train.trainer import train

    run = tmp_path / "exp"
    out = tmp_path / "assets" / "cog.pt"
    cfg = tiny_config(tiny_shards, run, "train.max_steps=2", "data.val=[]", f"export.path={out}")
    train(cfg, run)
    assert out.is_file()  # export.path at the end of the run
    est = PoseEstimator.from_pretrained(out)
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    for k, v in est.model.state_dict().items():
        assert torch.equal(v.cpu(), ck["model"][k]), k
    again = export_for_inference(run, tmp_path / "again.pt")  # from a run folder
    meta = torch.load(again, weights_only=False)["meta"]
    assert meta["train_step"] == 2 and "inference" not in meta
    # no inference sampling named: the estimator samples as in training (data.reader)
    assert (est.n_fine, est.n_coarse) == (meta["n_fine"], meta["n_coarse"])


def test_export_inference_sampling_is_the_estimators_default(tiny_shards, tmp_path):
    from cogpose.errors import InputError
    from cogpose.estimator import PoseEstimator
    from cogpose.train.checkpoint import check_inference, export_for_inference
    from cogpose.train.trainer import train

    run = tmp_path / "exp"
    out = tmp_path / "cog.pt"
    cfg = tiny_config(tiny_shards, run, "train.max_steps=1", "data.val=[]", f"export.path={out}",
                      'export.inference={"n_fine": 96, "n_coarse": 24}')  # fmt: skip
    train(cfg, run)
    meta = torch.load(out, weights_only=False)["meta"]
    assert meta["inference"] == {"n_fine": 96, "n_coarse": 24}
    assert (meta["n_fine"], meta["n_coarse"]) != (96, 24)  # the training sampling stays recorded beside it
    est = PoseEstimator.from_pretrained(out)
    assert (est.n_fine, est.n_coarse, est.image_size) == (96, 24, meta["image_size"])
    assert PoseEstimator.from_pretrained(out, n_fine=64, n_coarse=16).n_fine == 64  # explicit options win
    for bad, msg in [({"n_points": 5}, "unknown key 'n_points'"), ({"n_fine": 0}, "n_fine: expected a positive"),
                     ({"n_fine": 8, "n_coarse": 16}, "exceeds n_fine"), ({"n_fine": "512"}, "positive integer")]:
        with pytest.raises(InputError, match=msg):
            check_inference(bad)
    with pytest.raises(InputError, match="unknown key"):
        export_for_inference(run, tmp_path / "bad.pt", inference={"n_points": 5})
    # the novel views option is a choice, not a count: a checkpoint may name it, the estimator then uses it
    from cogpose.inference.checkpoint import checkpoint_sampling

    assert check_inference({"novel_views": True, "n_fine": 96}) == {"novel_views": True, "n_fine": 96}
    assert check_inference({"novel_views": "refine"}) == {"novel_views": "refine"}
    for bad in (1, "yes", None):
        with pytest.raises(InputError, match="novel_views: expected one of"):
            check_inference({"novel_views": bad})
    assert checkpoint_sampling({"inference": {"novel_views": "refine", "n_fine": 96}}) == {"n_fine": 96,
                                                                                           "novel_views": "refine"}
    assert checkpoint_sampling({"inference": {"novel_views": 1}, "novel_views": True}) == {}


def test_trainable_prefixes_freeze_the_rest(tiny_shards, tmp_path):
    from cogpose.errors import InputError
    from cogpose.train.trainer import Trainer

    cfg = tiny_config(tiny_shards, tmp_path / "run", "train.max_steps=3", "train.lr=1e-2", "train.val_every=0",
                      "data.val=[]", "train.trainable=[fine.conf_head]")
    t = Trainer(cfg, tmp_path / "run")
    t._setup()
    before = {k: v.detach().clone() for k, v in t.model.state_dict().items()}
    t._run()
    after = t.model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("fine.conf_head.") for k in moved), sorted(moved)
    # a prefix that names nothing is an error, not a silently frozen model
    bad = tiny_config(tiny_shards, tmp_path / "run2", "train.trainable=[fine.confhead]")
    with pytest.raises(InputError, match="fine.confhead"):
        Trainer(bad, tmp_path / "run2")._setup()


def test_stop_at_is_a_planned_resumable_stop(tiny_shards, tmp_path):
    from cogpose.train.trainer import train

    run = tmp_path / "run"
    cfg = tiny_config(tiny_shards, run, "train.max_steps=5", "train.stop_at=2", "train.val_every=0", "data.val=[]")
    s1 = train(cfg, run)
    assert s1["step"] == 2 and s1["interrupted"] and (run / "checkpoints" / "last.pt").is_file()
    assert train(cfg, run, resume=True)["step"] == 2  # resuming under the same stop does not train further
    s2 = train(tiny_config(tiny_shards, run, "train.max_steps=5", "train.val_every=0", "data.val=[]"), run, resume=True)
    assert s2["step"] == 5 and not s2["interrupted"]


@pytest.mark.slow
def test_compiled_network_trains_like_the_eager_one(tiny_shards, tmp_path):
    """train.compile=true (torch.compile of the network) gives the eager run's losses; checkpoints hold the plain
    module's weights (they load into an uncompiled model). Slow: compiling takes minutes on a CPU."""
    from cogpose.train.logging import read_metrics
    from cogpose.train.trainer import train

    base = ("train.max_steps=2", "train.val_every=0", "data.val=[]")
    train(tiny_config(tiny_shards, tmp_path / "eager", *base), tmp_path / "eager")
    train(tiny_config(tiny_shards, tmp_path / "comp", *base, "train.compile=true"), tmp_path / "comp")
    a, b = read_metrics(tmp_path / "eager" / "metrics.csv"), read_metrics(tmp_path / "comp" / "metrics.csv")
    assert len(b["loss"]) == 2 and abs(a["loss"][0] - b["loss"][0]) < 1e-3 * max(1.0, abs(a["loss"][0]))
    state = torch.load(tmp_path / "comp" / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
    assert not any(k.startswith("_orig_mod.") for k in state["model"])
