# The shipped checkpoint's last stage (0.1.0.dev6): the step-3047 checkpoint of train_cpu_wide_cont.yaml (shipped
# before, kept as checkpoints/cog_cont3047.pt) fine-tuned at the points it runs at, the paper's 1024 fine / 256 coarse
# (it was trained on 512 / 128). On both cores:
#   OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node 2 -m cogpose train --config configs/train_cpu_wide_1024.yaml
#   cogpose train --config configs/train_cpu_wide_1024.yaml --export src/cogpose/assets/cog_default.pt
# Measured 2026-12-16: 800 steps (6.4k pairs) in 35 minutes (2.3-2.9 s per step of 8 pairs on the two processes).
# Training curve flat to slightly worse (per 100 steps: inlier ratio 0.589 -> 0.556, loss 28.0 -> 30.2; validation,
# 100 pairs, network alone: median 39.7 / 40.8 deg at steps 400 / 800, 0.23 under 10 deg both), the network alone on
# the yardstick unchanged (seed 0: 99 vs 100 of 200 under 10 deg), but with the default pipeline over 5 draws (836
# distinct pairs) 675 vs 666 pairs under 10 deg for its start (90-120 deg 132 vs 127, 120-180 119 vs 116; sign test
# p 0.14) and 675 vs 651 for the untrained copy (p 0.01; 90-120 deg 132 vs 119, p 0.02); ycbv_real cross-scene pairs
# 32 vs 33 of 40 under 15 deg over 5 sampling seeds. Shipped as cog_default.pt for those yardstick numbers; the
# curve says the run itself should not go on.
base: train_cpu_wide_cont.yaml
run:
  dir: runs/cpu_wide_1024
  seed: 3
data:
  reader:
    n_fine: 1024
    n_coarse: 256
  cache:
    val_pairs: 100
train:
  # the checkpoint shipped before this run (step 3047 of train_cpu_wide_cont.yaml), kept as checkpoints/cog_cont3047.pt
  init_from: checkpoints/cog_cont3047.pt
  max_steps: 800
  lr: 5.0e-5
  warmup_steps: 20
  min_lr_ratio: 0.2
  ckpt_every: 25
  keep_last: 2
  val_every: 400
  val_pairs: 100
