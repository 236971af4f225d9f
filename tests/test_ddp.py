"""Data-parallel training: 2 CPU processes with the gloo backend (env:// rendezvous, as torchrun sets it up) train a
tiny COG for a few steps on sharded data; both ranks must end with identical weights (that moved)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from test_train import tiny_config, tiny_shards  # noqa: F401  (shared fixture)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(rank: int, world: int, port: int, cfg: dict, out_dir: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world), OMP_NUM_THREADS="1",
    )
    torch.set_num_threads(1)
    from cogpose.train.trainer import Trainer

    trainer = Trainer(cfg, cfg["run"]["dir"])
    summary = trainer.run()
    torch.save(
        {
            "state": {k: v.detach().cpu().clone() for k, v in trainer.model.state_dict().items()},
            # a point descriptor trained with the network (train.tune_descriptor) lives outside the DDP module
            "descriptor": {k: v.detach().cpu().clone() for k, v in getattr(trainer.backbone, "descriptor", torch.nn.Module()).state_dict().items()},
            "summary": {"step": summary["step"], "backend": trainer.dist.backend, "world": trainer.dist.world_size,
                        "micro_bs": trainer.micro_bs, "data": trainer.data_state},
        },
        Path(out_dir) / f"rank{rank}.pt",
    )


def test_two_process_gloo_ranks_hold_identical_weights(tiny_shards, tmp_path):
    run = tmp_path / "ddp_run"
    cfg = tiny_config(
        tiny_shards, run, "train.max_steps=4", "train.batch_size=4", "train.ckpt_every=2", "data.val=[]",
        "train.lr=1e-3",
    )
    port = _free_port()
    mp.spawn(_worker, args=(2, port, cfg, str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=False)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=False)
    assert r0["summary"]["backend"] == "gloo" and r0["summary"]["world"] == 2
    assert r0["summary"]["step"] == r1["summary"]["step"] == 4
    assert r0["summary"]["micro_bs"] == 2  # global batch 4 split over 2 ranks
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], r1["state"][k]), k
    # rank 0's checkpoint holds the same weights, and they really trained (step 2 -> step 4 moved them)
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    assert ck["step"] == 4 and ck["world_size"] == 2 and len(ck["data"]) == 2 and len(ck["rng"]) == 2
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], ck["model"][k]), k
    ck2 = torch.load(run / "checkpoints" / "step_00000002.pt", weights_only=False)
    moved = [k for k in ck2["model"] if ck2["model"][k].dtype.is_floating_point
             and not torch.equal(ck2["model"][k], ck["model"][k])]
    assert len(moved) > len(ck["model"]) // 2, "training did not change the weights"
    # rank RNG streams differ (each rank is seeded by its rank)
    assert not torch.equal(ck["rng"][0]["torch"], ck["rng"][1]["torch"])
    from cogpose.train.logging import read_csv

    assert [int(r["step"]) for r in read_csv(run / "metrics.csv")] == [1, 2, 3, 4]


def test_batch_must_divide_over_ranks_and_accumulation(tiny_shards, tmp_path):
    from cogpose.errors import InputError
    from cogpose.train.trainer import Trainer

    cfg = tiny_config(tiny_shards, tmp_path, "train.batch_size=3", "train.accum_steps=2")
    with pytest.raises(InputError, match="not divisible"):
        Trainer(cfg).run()


def test_gradient_accumulation_runs(tiny_shards, tmp_path):
    from cogpose.train.trainer import Trainer

    cfg = tiny_config(tiny_shards, tmp_path / "acc", "train.batch_size=4", "train.accum_steps=2",
                      "train.max_steps=2", "data.val=[]")
    t = Trainer(cfg)
    assert t.run()["step"] == 2 and t.micro_bs == 2
    assert t.data_state == {"epoch": 0, "batches": 4}  # 2 steps x 2 micro-batches consumed
