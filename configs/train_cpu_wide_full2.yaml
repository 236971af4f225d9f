# The 0.1.0.dev7 default (train_cpu_wide_full.yaml) trained on: 3000 more steps on all five bins with the wide bins
# weighted more (90-120 x1.5, 120-180 x2: where the network alone is weakest), 512 fine / 128 coarse points, run at
# 1024 / 256 as before. Tried, not shipped (below).
#   cogpose train --config configs/train_cpu_wide_full2.yaml                  # add --resume after a stop
#   cogpose train --config configs/train_cpu_wide_full2.yaml --export PATH
base: train_cpu_wide_full.yaml
run:
  dir: runs/cpu_wide_full2
  seed: 5
data:
  cache:
    bin_weights: [1.0, 1.0, 1.0, 1.5, 2.0]
train:
  init_from: src/cogpose/assets/cog_default.pt
  max_steps: 3000
#
# Measured (2026-12-24): 3000 steps in 33 minutes on one thread beside other jobs. The network alone loses on the
# trainer's validation (200 pairs: under 10 deg 0.145 at the start, 0.115 at step 3000; median 85.9 -> 88.1 deg).
# The default pipeline, five yardstick draws pooled (bench_wide.py --seed S --ycbv '' --methods
# "cog@CKPT:n_fine=1024+n_coarse=256", compare_wide.py against the shipped cog_default): 687 vs 681 of 836 pairs
# under 10 deg (29 / 23, sign test p 0.49; 90-120 deg 139 vs 132, p 0.14): not shipped. Its plan's match inlier share
# at 90-120 / 120-180 deg 0.45 / 0.34 against 0.45 / 0.33 (diag_confidence_overlap.py --per-bin 16 --ycbv ''), the
# confidences' overlap AUC there 0.73 / 0.63 against 0.71 / 0.59.
