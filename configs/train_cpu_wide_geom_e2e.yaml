# The descriptor trained with the network from the start (train.tune_descriptor): exactly train_cpu_wide_geom.yaml
# (the widened shipped network, the same seed, batches and 3000 steps), but the geom_all descriptor's weights are
# trained through the network's own losses instead of kept frozen; cog_geom (that recipe) is its control.
#   .venv/bin/python -c "from cogpose.inference.checkpoint import widen_checkpoint; widen_checkpoint('cog_default', \
#       'state/descriptor/geom_all/descriptor.pt', 'runs/geom_init.pt')"
#   cogpose train --config configs/train_cpu_wide_geom_e2e.yaml                   # add --resume after a stop
base: train_cpu_wide_geom.yaml
run:
  dir: runs/cpu_wide_geom_e2e
data:
  train: [data/wide/train/cache_xfeat_mnv2]
  val: [data/wide/val/cache_xfeat_mnv2]
train:
  tune_descriptor: true
export:
  path: runs/cpu_wide_geom_e2e/cog_geom_e2e.pt
#
# Measured (2026-12-24), batch by batch against cog_geom's own run (same batches): the training loss higher from
# step 100 on (+0.17 to +0.24 over steps 101-428, lower on 2-7 % of the batches); stopped at step 428 of 3000. With
# train.descriptor_lr_scale=0.1 (stopped at train.stop_at=600): +0.03 to +0.09, lower on 5-31 %. Not continued
# (docs/FEATURES.md, "The descriptor trained with the network").
