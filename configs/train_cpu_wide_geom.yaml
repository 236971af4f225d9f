# The feature candidate `geom + xfeat_mnv2` (docs/FEATURES.md) as the network's input: the frozen image features
# followed by the learned rotation-invariant point descriptor `geom_all` (state/descriptor/geom_all), 192 + 64 = 256
# columns. Starts from the shipped cog_default.pt widened with zero weights on the 64 new columns (the same outputs
# at step 0), then exactly the recipe of train_cpu_wide_full2.yaml (same seed, steps, bin weights): that run is this
# one's control, so the difference between the two is the descriptor's.
#   .venv/bin/python -c "from cogpose.inference.checkpoint import widen_checkpoint; widen_checkpoint('cog_default', \
#       'state/descriptor/geom_all/descriptor.pt', 'runs/geom_init.pt')"
#   cogpose cache-views data/wide/train data/wide/val --point-descriptor state/descriptor/geom_all/descriptor.pt
#   cogpose train --config configs/train_cpu_wide_geom.yaml                  # add --resume after a stop
base: train_cpu_wide_full2.yaml
run:
  dir: runs/cpu_wide_geom
  seed: 5
data:
  train: [data/wide/train/cache_xfeat_mnv2+geom]
  val: [data/wide/val/cache_xfeat_mnv2+geom]
backbone:
  name: xfeat_mnv2
  point_descriptor: state/descriptor/geom_all/descriptor.pt
model:
  semantic: {hidden: 96}   # the widened network keeps its semantic head's width (max(32, 192 // 2))
train:
  init_from: runs/geom_init.pt
#
# Measured (2026-12-24): 3000 steps in 40 minutes on one thread beside one other job; exported as the named
# checkpoint checkpoints/cog_geom.pt (`--checkpoint cog_geom`; the descriptor's weights inside it). Against its
# control (train_cpu_wide_full2.yaml, the same batches) the training loss is lower on 91-100 % of the steps, but
# the network's plan barely moves (inlier share 0.46 / 0.34 at 90-120 / 120-180 deg vs 0.45 / 0.34) and the network
# alone does not (0.110 vs 0.115 under 10 deg). The default pipeline, five yardstick draws pooled: 695 vs 681 of
# 836 for the shipped cog_default (35 / 21, sign test p 0.081), 687 for the control; not shipped (docs/FEATURES.md).
# Continued to 6000 steps beside the control (`--resume train.max_steps=6000`; state state/cpu_wide_geom/last.pt):
# 689 vs 681 for cog_default (p 0.31), vs 675 for the control at 6000 steps (p 0.076): not better than step 3000.
# To continue it: mkdir -p runs/cpu_wide_geom/checkpoints && cp state/cpu_wide_geom/last.pt runs/cpu_wide_geom/checkpoints/
#   && cogpose train --config configs/train_cpu_wide_geom.yaml --resume train.max_steps=N  (needs the described caches)
