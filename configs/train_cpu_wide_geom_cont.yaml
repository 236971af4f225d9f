# Control of train_cpu_wide_geom_tuned.yaml: cog_geom continued 1500 steps on the same batches with the
# descriptor frozen (its columns read from the described cache), so that the difference is the descriptor's training.
#   cogpose train --config configs/train_cpu_wide_geom_cont.yaml                  # add --resume after a stop
base: train_cpu_wide_geom.yaml
run:
  dir: runs/cpu_wide_geom_cont
train:
  init_from: checkpoints/cog_geom.pt
  max_steps: 1500
export:
  path: runs/cpu_wide_geom_cont/cog_geom_cont.pt
#
# Measured (2026-12-24): 1500 steps in 22 minutes on one thread; five yardstick draws 683 of 836 (cog_geom, its
# start, 695: the second warmup costs more than the steps give back).
