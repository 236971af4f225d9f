# The descriptor trained with the network (train.tune_descriptor): cog_geom (train_cpu_wide_geom.yaml, 3000 steps
# with the frozen geom_all descriptor) continued 1500 steps with the descriptor's weights trained through the
# network's own losses, each view described every step from its 1024 stored points of the base cache.
# Its control is train_cpu_wide_geom_cont.yaml: the same steps and batches with the descriptor frozen.
#   cogpose train --config configs/train_cpu_wide_geom_tuned.yaml                 # add --resume after a stop
base: train_cpu_wide_geom.yaml
run:
  dir: runs/cpu_wide_geom_tuned
data:
  train: [data/wide/train/cache_xfeat_mnv2]
  val: [data/wide/val/cache_xfeat_mnv2]
train:
  init_from: checkpoints/cog_geom.pt
  max_steps: 1500
  tune_descriptor: true
export:
  path: runs/cpu_wide_geom_tuned/cog_geom_tuned.pt
#
# Measured (2026-12-24): 1500 steps in 49 minutes on one thread (1.66 s a step, the control 0.66 s). Against the
# control on the same batches: training loss slightly higher (lower on 41 % of the steps), plan inlier share
# 0.46 / 0.33 vs 0.46 / 0.32 at 90-120 / 120-180 deg, five yardstick draws 678 vs 683 of 836 (p 0.60; cog_default
# 681, cog_geom 695). Not kept (docs/FEATURES.md, "The descriptor trained with the network").
