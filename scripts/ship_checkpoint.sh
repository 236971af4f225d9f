#!/usr/bin/env bash
# Reproduces the shipped checkpoint (src/cogpose/assets/cog_default.pt) on a CPU machine: the wide-baseline
# recipe configs/train_cpu_wide.yaml, warm-started from the <= 45 deg checkpoint of the first recipe
# (configs/train_cpu_ship.yaml, kept in git history and at assets/cog_ship45.pt). README.md ("The shipped
# checkpoint") records the data, steps, time and the yardstick numbers.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
bash scripts/make_data.sh
if [ -d runs/cpu_wide/checkpoints ]; then RESUME=--resume; else RESUME=; fi
$PY -m cogpose train --config configs/train_cpu_wide.yaml $RESUME
$PY -m cogpose train --config configs/train_cpu_wide.yaml --export src/cogpose/assets/cog_default.pt
$PY -m cogpose plot-training runs/cpu_wide
