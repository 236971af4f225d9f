# The recipe for the whole rotation range on this 2-core CPU (the shipped checkpoint's successor).
#
#   bash scripts/make_data.sh          # renders data/wide/{train,val} and builds their view caches
#   cogpose train --config configs/train_cpu_wide.yaml            # add --resume after a stop
#   cogpose train --config configs/train_cpu_wide.yaml --export src/cogpose/assets/cog_default.pt
#
# What changed against configs/train_cpu_ship.yaml (<= 45 deg pairs, 2700 steps) and why:
# * data: `cogpose synth --views-per-scene 8` shards: each object is seen in 2 static layouts from 8 independent
#   cameras, so pairs of one layout cover 0-180 deg (independently posed views are nearly all > 90 deg apart:
#   only 0.75 % of random rotation pairs lie under 30 deg, which is why the old recipe had to filter hard);
# * fast path: pairs come from the per-view cache of points + frozen backbone features (data.cache), drawn by
#   GT-rotation bin, so every bin is represented in every batch instead of whatever a streaming buffer offers;
# * warm start from the first shipped checkpoint (<= 45 deg pairs; kept as checkpoints/cog_ship45.pt, train.init_from)
#   and a short curriculum (<= 60 deg, then
#   <= 90, then everything) that keeps the easy bins in the mix (bin_weights);
# * same network (small_conf, 0.44 M parameters), losses (supervised variant + GT correspondence loss) and
#   512 / 128 points as the shipped recipe, so inference speed is unchanged.
#   Model size tried (2026-12-16): a wider network (model.hidden_dim=128, model.embedding.dim=64: 1.62 M
#   parameters, 1.73 s per step vs 1.18) against this one, both from random weights with this recipe, side by side
#   on one core each for 35 minutes (runs/size_wide, runs/size_small: `cogpose train --config
#   configs/train_cpu_wide.yaml --run-dir runs/size_wide train.init_from=null train.val_pairs=100
#   data.cache.val_pairs=100 train.val_every=300 model.hidden_dim=128 model.embedding.dim=64`). Validation (100
#   pairs of every bin, the network alone), median rotation error / share under 10 deg: wide 58.2 / 0.18, 54.0 /
#   0.19, 51.4 / 0.19, 50.5 / 0.22 at steps 300-1200; small 59.3 / 0.20, 59.1 / 0.20, 44.0 / 0.20, 43.3 / 0.21,
#   44.1 / 0.24, 53.1 / 0.22 at steps 300-1800. At equal CPU time (wide 1200 vs small 1800 steps) level, at
#   equal steps the small one ahead, all within the 100-pair spread (the small run's median moved 43-53 deg
#   between validations): no sign that width pays at this budget, so the shipped size stays.
base: train_cpu_ship.yaml
run:
  dir: runs/cpu_wide
  seed: 1
data:
  train: [data/wide/train]
  val: [data/wide/val]
  num_workers: 0
  cache:
    enabled: true
    pairs_per_epoch: 4000
    val_pairs: 200
    bin_weights: [1.5, 1.5, 1.0, 1.0, 1.0]
    max_rotation_deg: 180.0
    curriculum: [[0, 60.0], [2400, 90.0], [8000, 180.0]]
  reader:
    max_rotation_deg: null
loss:
  # steps 0-1613 of the shipped run used the paper's pseudo labels ("pseudo"); the run was stopped there and
  # resumed with GT-overlap labels, because the pseudo labels stayed at ~0.82 on every point (phi_pose ~0.94 at
  # alpha_g = 60) and the confidences never learned where the overlap is (see cogpose.losses.default_loss_conf)
  conf_label: gt_overlap
train:
  threads: 1
  init_from: checkpoints/cog_ship45.pt   # the first shipped checkpoint (<= 45 deg recipe)
  batch_size: 8
  max_steps: 5500
  lr: 2.0e-4
  warmup_steps: 50
  ckpt_every: 100
  keep_last: 2
  val_every: 500
  val_pairs: 200
