"""Training throughput on this CPU: the old streaming path vs the view-cache fast path, side by side in one run.

    .venv/bin/python benchmarks/bench_train_throughput.py --shards data/wide/train --steps 30 --threads 1

Every row trains the shipped recipe's network and losses (``configs/train_cpu_wide.yaml``: small_conf, global
batch 8, 512 / 128 points, supervised losses + GT correspondence loss, GT-overlap confidence labels) on the same
shards with the same number of torch threads per process, one row after the other:

* ``stream``: the old path: ``ShardPairDataset`` decodes images, back-projects, samples and crops every pair in
  one DataLoader worker process, and the frozen backbone runs at every step in the training process;
* ``cache``: ``data.cache``: pairs are drawn from the per-view cache (``cogpose cache-views``), no image decoding
  and no backbone pass, one process;
* ``cache + compile`` (``--compile``): the cache path with ``train.compile=true`` (``torch.compile`` of the
  network, forward and backward; the first steps compile for minutes and are left out with ``--warmup``, which
  ``--compile`` raises to at least 10);
* ``cache + bf16`` (``--bf16``): the cache path with ``train.precision=bf16`` (autocast: the network's linear
  layers and attention in bfloat16, which this CPU's AMX units multiply natively; the OT solve, the SVD and the
  geometry stay in float32, see ``cogpose.model.cog``), and the same for the ``N``-rank row;
* ``cache x N ranks`` (``--ranks N``, default 2): the cache path data-parallel over ``N`` CPU processes
  (``torchrun``, gloo, the same global batch of 8 split over the ranks: the recipe and its optimisation are
  unchanged). On a 2-core machine this is how the fast path uses both cores; the stream path already occupies
  two (its loader worker and the training process).

Reports training pairs per second (median over the steps after ``--warmup``), the time per step split into data
wait and compute, and the ratios to ``stream``. Wall-clock numbers depend on what else runs on the machine: run it
on a quiet machine, or read only the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "configs" / "train_cpu_wide.yaml"


def _overrides(kind: str, shards: str, steps: int, threads: int, compile_: bool = False, bf16: bool = False) -> list[str]:
    over = [f"data.train=[{shards}]", "data.val=[]", f"train.max_steps={steps}", f"train.threads={threads}",
            "train.progress=false", "train.ckpt_every=0", "train.val_every=0", "train.tensorboard=false",
            "data.reader.max_rotation_deg=null", "train.init_from=null"]  # fmt: skip
    if kind == "stream":
        over += ["data.cache.enabled=false", "data.num_workers=1"]
    else:
        over += ["data.cache.enabled=true", "data.num_workers=0"]
    if compile_:
        over.append("train.compile=true")
    if bf16:
        over.append("train.precision=bf16")
    return over


def run(kind: str, shards: str, steps: int, threads: int, ranks: int = 1, compile_: bool = False,
        bf16: bool = False) -> dict:
    """Train ``steps`` steps of the recipe in a temporary run directory -> its metrics columns."""
    from cogpose.train.logging import read_metrics
    from cogpose.train.trainer import load_run_config, train

    over = _overrides(kind, shards, steps, threads, compile_, bf16)
    with tempfile.TemporaryDirectory() as tmp:
        if ranks == 1:
            cfg = load_run_config(RECIPE, over + [f"run.dir={tmp}"])
            train(cfg, tmp)
        else:
            env = dict(os.environ, OMP_NUM_THREADS=str(threads))
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}",
                   "-m", "cogpose", "train", "--config", str(RECIPE), "--run-dir", tmp, *over]  # fmt: skip
            subprocess.run(cmd, check=True, env=env, cwd=REPO, stdout=subprocess.DEVNULL)
        return read_metrics(Path(tmp) / "metrics.csv")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", default="data/wide/train")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--ranks", type=int, default=2, help="processes of the data-parallel cache row (0: no such row)")
    ap.add_argument("--compile", action="store_true", help="add a 'cache + compile' row (train.compile=true)")
    ap.add_argument("--bf16", action="store_true", help="add 'cache + bf16' rows (train.precision=bf16)")
    args = ap.parse_args()
    rows = {}
    # (row name, data path, ranks, compile, bf16)
    kinds = [("stream", "stream", 1, False, False), ("cache", "cache", 1, False, False)]
    kinds += [("cache + compile", "cache", 1, True, False)] if args.compile else []
    kinds += [("cache + bf16", "cache", 1, False, True)] if args.bf16 else []
    if args.ranks > 1:
        kinds += [(f"cache x {args.ranks} ranks", "cache", args.ranks, False, False)]
        kinds += [(f"cache x {args.ranks} ranks + bf16", "cache", args.ranks, False, True)] if args.bf16 else []
    for name, kind, ranks, comp, bf16 in kinds:
        warm = max(args.warmup, 10) if comp else args.warmup  # compiling takes the first steps
        m = run(kind, args.shards, args.steps + warm - args.warmup, args.threads, ranks, comp, bf16)
        sl = slice(warm, None)
        rows[name] = {
            "pairs_per_s": statistics.median(m["pairs_per_s"][sl]),
            "step_s": statistics.median(m["time_step_s"][sl]),
            "data_s": statistics.median(m["time_data_s"][sl]),
        }
        r = rows[name]
        print(f"{name}: {r['pairs_per_s']:.2f} pairs/s, {r['step_s']:.3f} s/step ({r['data_s']:.3f} s of it waiting "
              "for data)", flush=True)
    base = rows["stream"]["pairs_per_s"]
    print("\n| path | training pairs / s | s / step | of which data wait (s) | vs stream |\n|---|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['pairs_per_s']:.2f} | {r['step_s']:.3f} | {r['data_s']:.3f} | "
              f"{r['pairs_per_s'] / base:.2f}x |")
    print(f"\n({args.steps} steps each, {args.threads} torch thread(s) per process, global batch 8, 512/128 points, "
          f"recipe {RECIPE.relative_to(REPO)})")


if __name__ == "__main__":
    main()
