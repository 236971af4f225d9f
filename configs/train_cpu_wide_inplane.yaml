# The in-plane rotation search in training: exactly the recipe of train_cpu_wide_full2.yaml (the same start, seed,
# batches and bin weights: that run is the control), with every training pair's query described at the in-plane
# rotation (of 4: 0 / 90 / 180 / 270 deg) whose matches agree on one pose, as the estimator's `inplane=4` does at
# inference (cogpose.features.inplane). Needs the rolled caches beside the frozen ones:
#   for d in 90 180 270; do cogpose cache-views data/wide/train data/wide/val --roll $d; done
#   cogpose train --config configs/train_cpu_wide_inplane.yaml                  # add --resume after a stop
base: train_cpu_wide_full2.yaml
run:
  dir: runs/cpu_wide_inplane
data:
  cache:
    inplane: 4
export:
  path: runs/cpu_wide_inplane/cog_inplane.pt
  inference: {n_fine: 1024, n_coarse: 256, inplane: 4}
#
# Measured (2026-12-24): 3000 steps in 45 minutes on one thread; exported and kept as checkpoints/cog_inplane.pt
# (resumable state state/cpu_wide_inplane/last.pt). Five yardstick draws pooled (836 pairs): the default pipeline
# 659 vs 681 of the shipped cog_default under 10 deg (39 / 61, sign test p 0.035); the network alone
# (pipeline=paper, both with the search) 352 vs 444; ycbv_real cross-scene pairs 24 vs 22 of 40: not shipped
# (docs/FEATURES.md, candidate e).
