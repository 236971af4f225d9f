# Tried 2026-12-17, not kept: the shipped checkpoint (train_cpu_wide_1024.yaml) fine-tuned further at 1024 / 256
# points on twice the training views: data/wide/train plus data/wide/train2, a second render of the same 86
# training meshes with another seed (TRAIN2=1 bash scripts/make_data.sh renders it). Why: the runs before saw 1376 training
# images (86 meshes x 16 views) for 11k+ steps; their training curves went flat while validation stayed at a
# median of ~40 deg for the network alone, the pattern of a model that has seen its few views too often.
# On both cores (data/wide/train2: TRAIN2=1 bash scripts/make_data.sh):
#   OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node 2 -m cogpose train --config configs/train_cpu_wide_more.yaml
#   cogpose train --config configs/train_cpu_wide_more.yaml --export runs/cpu_wide_more/export.pt
# TRIED, NOT KEPT. Measured 2026-12-17: 1500 steps (12k pairs) in 60 minutes (2.2-2.6 s per step). Training
# inlier ratio per 250 steps 0.547 / 0.549 / 0.566 / 0.558 / 0.564 / 0.554 (first 100 steps 0.536, where the run
# before, on the old views only, started at 0.589: consistent with a network that partly knows its 1376 views);
# validation (100 pairs, network alone) median 41.7 / 44.7 / 46.6 deg, 0.21 / 0.24 / 0.23 under 10 deg at steps
# 500 / 1000 / 1500 (start: 39.7-40.8 deg, 0.23): flat. Yardstick, default inference, pairs under 10 deg, 5 draws
# (seeds 0-4, 836 distinct pairs; benchmarks/compare_wide.py): 668 vs 675 for its start (the shipped checkpoint;
# 0-30 / 30-60 / 60-90 / 90-120 / 120-180 deg: 117 / 156 / 151 / 127 / 117 vs 119 / 154 / 151 / 132 / 119; sign
# test p 0.35), 668 vs 651 for the untrained copy; seed 0 alone 169 vs 172 (60-90 deg 35 vs 35 as before);
# ycbv_real cross-scene pairs under 15 deg 6 of 8 (seed 0) and 28 of 40 over sampling seeds 0-4 (shipped: 8 and
# 32); ycbv_real AR 93.0 (shipped 93.1). So twice the views of the same 86 meshes does not help at this budget:
# not shipped, not continued.
base: train_cpu_wide_1024.yaml
run:
  dir: runs/cpu_wide_more
  seed: 4
data:
  train: [data/wide/train, data/wide/train2]
train:
  # the checkpoint shipped since 0.1.0.dev6 (train_cpu_wide_1024.yaml; cog_default.pt as of commit 9685cac)
  init_from: src/cogpose/assets/cog_default.pt
  max_steps: 1500
  lr: 5.0e-5
  warmup_steps: 20
  min_lr_ratio: 0.2
  ckpt_every: 25
  keep_last: 2
  val_every: 500
  val_pairs: 100
