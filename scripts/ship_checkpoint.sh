#!/usr/bin/env bash
# Reproduces the shipped checkpoint (src/cogpose/assets/cog_default.pt) on a CPU machine: the wide-baseline
# recipe configs/train_cpu_wide.yaml, warm-started from the <= 45 deg checkpoint of the first recipe
# (configs/train_cpu_ship.yaml, kept in git history and at checkpoints/cog_ship45.pt) -> checkpoints/cog_wide5060.pt; then
# its continuation configs/train_cpu_wide_cont.yaml -> checkpoints/cog_cont3047.pt, then its fine-tune at 1024 / 256
# points configs/train_cpu_wide_1024.yaml -> checkpoints/cog_1024_800.pt, then its training on all five rotation bins
# configs/train_cpu_wide_full.yaml -> assets/cog_default.pt. The stages before 0.1.0.dev7 ran with a pair sampler
# that never drew the 120-180 deg bin (CHANGELOG, Fixed); rerun with today's code they draw it, so they differ.
# docs/TRAINING.md ("The shipped checkpoint") describes the stages; docs/tried/training.md records the data, steps,
# time and yardstick numbers.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
bash scripts/make_data.sh
if [ -d runs/cpu_wide/checkpoints ]; then RESUME=--resume; else RESUME=; fi
$PY -m cogpose train --config configs/train_cpu_wide.yaml $RESUME
$PY -m cogpose train --config configs/train_cpu_wide.yaml --export checkpoints/cog_wide5060.pt
$PY -m cogpose plot-training runs/cpu_wide
# then the continuation (configs/train_cpu_wide_cont.yaml, warm start from cog_wide5060.pt); cog_cont3047.pt (the
# shipped checkpoint of 0.1.0.dev4 and dev5) is its step 3047 (it was stopped there: STEPS=3047, train.stop_at). Its resumable state is
# committed (state/cpu_wide_cont/last.pt): copied into the run folder when there is none, so this resumes from it.
STEPS=${STEPS:-3047}
if [ ! -d runs/cpu_wide_cont/checkpoints ] && [ -f state/cpu_wide_cont/last.pt ]; then
    mkdir -p runs/cpu_wide_cont/checkpoints && cp state/cpu_wide_cont/last.pt runs/cpu_wide_cont/checkpoints/
fi
if [ -d runs/cpu_wide_cont/checkpoints ]; then RESUME=--resume; else RESUME=; fi
$PY -m cogpose train --config configs/train_cpu_wide_cont.yaml $RESUME train.stop_at=$STEPS
$PY -m cogpose train --config configs/train_cpu_wide_cont.yaml --export checkpoints/cog_cont3047.pt
$PY -m cogpose plot-training runs/cpu_wide_cont
# last stage (0.1.0.dev6): that checkpoint fine-tuned at the paper's 1024 / 256 points for 800 steps on both cores
# (configs/train_cpu_wide_1024.yaml) -> the shipped assets/cog_default.pt
if [ -d runs/cpu_wide_1024/checkpoints ]; then RESUME=--resume; else RESUME=; fi
OMP_NUM_THREADS=1 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cogpose train \
    --config configs/train_cpu_wide_1024.yaml $RESUME
$PY -m cogpose train --config configs/train_cpu_wide_1024.yaml --export checkpoints/cog_1024_800.pt
$PY -m cogpose plot-training runs/cpu_wide_1024
# 0.1.0.dev7: the same network on all five GT-rotation bins (the 120-180 deg pairs; configs/train_cpu_wide_full.yaml)
if [ ! -d runs/cpu_wide_full/checkpoints ] && [ -f state/cpu_wide_full/last.pt ]; then
    mkdir -p runs/cpu_wide_full/checkpoints && cp state/cpu_wide_full/last.pt runs/cpu_wide_full/checkpoints/
fi
if [ -d runs/cpu_wide_full/checkpoints ]; then RESUME=--resume; else RESUME=; fi
$PY -m cogpose train --config configs/train_cpu_wide_full.yaml $RESUME
$PY -m cogpose train --config configs/train_cpu_wide_full.yaml --export src/cogpose/assets/cog_default.pt
$PY -m cogpose plot-training runs/cpu_wide_full
