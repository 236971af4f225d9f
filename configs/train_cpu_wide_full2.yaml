# The 0.1.0.dev7 default (train_cpu_wide_full.yaml) trained on: 3000 more steps on all five bins with the wide bins
# weighted more (90-120 x1.5, 120-180 x2: where the network alone is weakest), 512 fine / 128 coarse points, run at
# 1024 / 256 as before. A candidate, not the shipped checkpoint unless the yardstick says so.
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
