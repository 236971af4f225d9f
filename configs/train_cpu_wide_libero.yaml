# Tried 2026-12-17, not kept: the shipped checkpoint fine-tuned at 1024 / 256 points with 34 more distinct objects:
# data/wide/train plus data/libero/train, 544 views (34 objects x 2 layouts x 8 cameras) of the LIBERO-PRO meshes
# that pass the evaluation-object check (scripts/import_libero_meshes.py; HOPE groceries, scanned kitchenware,
# TurboSquid models; colour variants and look-alikes of YCB-V / LINEMOD objects dropped). Why: twice the views of
# the same 86 meshes did not help (train_cpu_wide_more.yaml); more distinct objects is the other data lever.
#   .venv/bin/python scripts/import_libero_meshes.py
#   .venv/bin/python -m cogpose synth --meshes data/libero/meshes --split all --out data/libero/train --num-images 544 \
#       --views-per-object 16 --views-per-scene 8 --images-per-shard 96 --seed 23 --workers 2
#   .venv/bin/python -m cogpose cache-views data/libero/train
#   OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node 2 -m cogpose train --config configs/train_cpu_wide_libero.yaml
# TRIED, NOT KEPT. Measured 2026-12-17: 500 steps (4k pairs) in 23 minutes on both cores. Training inlier ratio
# per 100 steps 0.583 / 0.560 / 0.541 / 0.585 / 0.543; validation (100 pairs, network alone) 0.20 / 0.21 under 10 deg
# at steps 250 / 500 (median 38.3 / 41.5 deg): flat. Yardstick, default inference, pairs under 10 deg over 5 draws
# (836 distinct pairs): 660 vs 675 for its start, the shipped checkpoint (0-30 / 30-60 / 60-90 / 90-120 / 120-180
# deg: 117 / 154 / 152 / 123 / 114 vs 119 / 154 / 151 / 132 / 119; sign test p 0.017, 90-120 deg 1 / 10 only-each,
# p 0.012), 660 vs 651 for the untrained copy; seed 0 165 vs 172. Worse: not shipped, not continued.
base: train_cpu_wide_1024.yaml
run:
  dir: runs/cpu_wide_libero
  seed: 5
data:
  train: [data/wide/train, data/libero/train]
train:
  # the checkpoint shipped since 0.1.0.dev6 (train_cpu_wide_1024.yaml; cog_default.pt as of commit 9685cac)
  init_from: src/cogpose/assets/cog_default.pt
  max_steps: 500
  lr: 5.0e-5
  warmup_steps: 20
  min_lr_ratio: 0.2
  ckpt_every: 25
  keep_last: 2
  val_every: 250
  val_pairs: 100
