# The shipped checkpoint's recipe continued with the 120-180 deg pairs it never saw. Before 0.1.0.dev7 the cached
# pair sampler never drew the widest GT-rotation bin: its upper edge is 180.01 (so that 180 deg falls in it) and
# the test "upper edge <= max_rotation_deg" with max_rotation_deg 180 left it out, so every GT-trained
# checkpoint (train_cpu_wide*.yaml, the descriptors of docs/FEATURES.md) learned from pairs under 120 deg only.
# Here: the shipped cog_default.pt (kept as checkpoints/cog_1024_800.pt) trained on all five bins, the widest
# weighted 1.5 (new to the network), at 512 fine / 128 coarse points (train_cpu_wide_cont.yaml's; a step at 1024 /
# 256 costs ~5x), run at 1024 / 256 as before.
#   cogpose train --config configs/train_cpu_wide_full.yaml                  # add --resume after a stop
#   cogpose train --config configs/train_cpu_wide_full.yaml --export PATH
base: train_cpu_wide_cont.yaml
run:
  dir: runs/cpu_wide_full
  seed: 4
data:
  cache:
    bin_weights: [1.0, 1.0, 1.0, 1.0, 1.5]
    curriculum: [[0, 180.0]]
train:
  init_from: checkpoints/cog_1024_800.pt
  max_steps: 3000
  lr: 1.0e-4
  warmup_steps: 50
  ckpt_every: 100
  keep_last: 2
  val_every: 500
#
# Measured (2026-12-24): 3000 steps (24k pairs) in 38 minutes on one thread beside other jobs; exported as
# src/cogpose/assets/cog_default.pt (0.1.0.dev7); resumable state state/cpu_wide_full/last.pt. The training curve is
# flat (per 300 steps: rotation error of the network alone 82.7 -> 80.5 deg, match inlier ratio 0.44 -> 0.44; the
# batches now hold 120-180 deg pairs), and so is the validation (the network alone, 200 pairs now including the 120-180
# bin: median 83.3 deg at step 500, 81.8 at 3000, 0.145 under 10 deg), but the default pipeline gains: five
# yardstick draws pooled (bench_wide.py --seed S --ycbv '', compare_wide.py), 681 vs 650 of 836 pairs under 10 deg
# for the checkpoint it started from (45 / 14, sign test p < 0.001; 60-90 deg 152 vs 144, p 0.02; 90-120 132 vs
# 121, p 0.04; 120-180 124 vs 113, p 0.02) and 681 vs 640 for the untrained copy (p < 0.001). The real check
# (ycbv_real, seen after the choice): AR 91.8 vs 92.2; its 8 cross-scene pairs (all one object, the mustard
# bottle) under 15 deg over sampling seeds 0-4 22 vs 28 of 40 (several now end at 10-11 deg instead of 3-5).
# ycbv_real AR over estimator seeds 0-4: 91.8 / 90.5 / 91.1 / 91.3 / 89.2 (mean 90.8) against 92.2 / 92.5 / 92.3 / 93.1 /
# 92.0 (mean 92.4) for cog_1024_800.
