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
