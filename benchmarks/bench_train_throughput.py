"""Training throughput on this CPU: the shipped recipe's streaming path vs the view-cache fast path, side by side.

    .venv/bin/python benchmarks/bench_train_throughput.py --shards data/wide/train --steps 30 --threads 1

Both runs use the same network (configs/train_cpu_ship.yaml: small_conf, batch 8, 512 / 128 points, supervised
losses + GT correspondence loss), the same shards and the same number of torch threads, one after the other in one
process:

* ``stream``: the old path: ``ShardPairDataset`` decodes images, back-projects, samples and crops every pair in a
  DataLoader worker, and the frozen backbone runs at every step;
* ``cache``: ``data.cache``: pairs are drawn from the per-view cache (``cogpose cache-views``), no image decoding and
  no backbone pass.

Reports training pairs per second (median over the steps after ``--warmup``), the time per step split into data
wait and compute, and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def run(kind: str, shards: str, steps: int, threads: int, extra: list[str]) -> dict:
    from cogpose.train.logging import read_metrics
    from cogpose.train.trainer import load_run_config, train

    over = [f"data.train=[{shards}]", "data.val=[]", f"train.max_steps={steps}", f"train.threads={threads}",
            "train.progress=false", "train.ckpt_every=0", "train.val_every=0", "train.tensorboard=false",
            "data.reader.max_rotation_deg=null"]  # fmt: skip
    if kind == "cache":
        over += ["data.cache.enabled=true", "data.num_workers=0"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_run_config(REPO / "configs" / "train_cpu_ship.yaml", over + [f"run.dir={tmp}"] + extra)
        train(cfg, tmp)
        m = read_metrics(Path(tmp) / "metrics.csv")
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", default="data/wide/train")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    rows = {}
    for kind in ("stream", "cache"):
        m = run(kind, args.shards, args.steps, args.threads, [])
        sl = slice(args.warmup, None)
        rows[kind] = {
            "pairs_per_s": statistics.median(m["pairs_per_s"][sl]),
            "step_s": statistics.median(m["time_step_s"][sl]),
            "data_s": statistics.median(m["time_data_s"][sl]),
        }
        print(f"{kind}: {rows[kind]['pairs_per_s']:.2f} pairs/s, {rows[kind]['step_s']:.3f} s/step "
              f"({rows[kind]['data_s']:.3f} s of it waiting for data)", flush=True)
    ratio = rows["cache"]["pairs_per_s"] / rows["stream"]["pairs_per_s"]
    print("\n| path | training pairs / s | s / step | of which data wait (s) |\n|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['pairs_per_s']:.2f} | {r['step_s']:.3f} | {r['data_s']:.3f} |")
    print(f"\nratio cache / stream: {ratio:.2f}x ({args.steps} steps each, {args.threads} thread(s), batch 8, 512/128 points)")


if __name__ == "__main__":
    main()
