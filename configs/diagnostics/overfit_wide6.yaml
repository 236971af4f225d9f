# Underfitting diagnostic (2026-12-17): can the shipped network fit wide pairs at all?
# Six training objects only (361 cached views of data/wide/train; one of them, id 40, has a continuous symmetry,
# which the yardstick leaves out and which caps its inlier ratio against one GT), pairs 90-180 deg only, from the
# shipped checkpoint at 512 / 128 points, lr 2e-4 constant, one thread:
#   .venv/bin/python scripts/make_overfit_cache.py          # -> data/overfit/cache (needs scripts/make_data.sh first)
#   cogpose train --config configs/diagnostics/overfit_wide6.yaml
# Variants (same config, run folders as in docs/images/underfit_diagnosis.png):
#   --run-dir runs/overfit_wide6_lr1e3 train.lr=1e-3 train.max_steps=500
#   --run-dir runs/overfit_wide6_lr1e3_conf1 train.lr=1e-3 loss.gamma_conf=1 train.max_steps=500
#   from random weights on all bins (C="train.init_from=null data.cache.bin_weights=[1,1,1,1,1] train.lr=3e-4
#   train.warmup_steps=50 train.max_steps=3000 train.val_every=100000", stopped by hand after 40 minutes):
#   --run-dir runs/cap_small $C
#   --run-dir runs/cap_paper $C model.hidden_dim=256 model.embedding.dim=256 model.coarse.num_blocks=3
#       model.fine.num_blocks=3 model.local_k=16 model.semantic.dim=64
#   the control with oracle view-invariant features (object-frame Fourier features instead of the backbone's):
#   .venv/bin/python scripts/make_overfit_cache.py --oracle-noise 0 --out data/overfit/oracle
#   --run-dir runs/cap_small_oracle $C data.train=[data/overfit/oracle] data.val=[data/overfit/oracle]  (stopped at 443)
# and the memorisation check on 2 of the objects x 6 views (12 views, 60 ordered pairs, 46 of them 90-180 deg):
#   .venv/bin/python scripts/make_overfit_cache.py --src data/overfit/cache --ids 11,13 --max-views 6 --out data/overfit/tiny
#   --run-dir runs/overfit_tiny_full data.train=[data/overfit/tiny] data.val=[data/overfit/tiny] train.max_steps=300
#       data.cache.val_pairs=16 train.val_pairs=16
#
# Measured 2026-12-17 (per 100 training steps, first vs last; the network alone on its own training pairs):
# * 6 objects, 800 steps (15 min): match inlier ratio 0.297 -> 0.347, coarse match cross-entropy 4.39 -> 4.01 nats
#   (a uniform row over the 128 coarse points is 4.85), confidence BCE (coarse) 1.15 -> 1.01, training rotation
#   error 105 -> 94 deg; validation on 64 pairs of the same views 112 / 110 / 105 / 107 deg median at steps
#   200-800. It does not fit them. Steps 401-500 at lr 2e-4: inlier ratio 0.35, cross-entropy 4.11; at lr 1e-3:
#   0.35, 4.09, the same; at lr 1e-3 with loss.gamma_conf=1: 0.37, 3.99, a little faster.
# * From random weights (all bins): paper size vs shipped size level at equal steps (inlier ratio 0.37 / 0.37 at
#   steps 101-200, 0.40 / 0.40 at 201-300; the paper size takes 5-8x the time per step); the shipped size reaches
#   0.47 (cross-entropy 3.63) at step 1433.
# * The control, oracle features, from random weights: inlier ratio 0.75 over steps 1-100, 0.85 at 201-300; per bin
#   after 443 steps (benchmarks/diag_fit_bins.py --cache data/overfit/oracle, 32 pairs per bin) plan inliers 0.88 /
#   0.93 / 0.89 / 0.69 / 0.81, network pose under 10 deg 0.62 / 0.66 / 0.53 / 0.44 / 0.47; with the backbone features
#   (runs/cap_small, 1433 steps, --cache data/overfit/cache) 0.59 / 0.56 / 0.40 / 0.23 / 0.21 and 0.28 / 0.09 / 0.09 /
#   0.03 / 0.06. The machinery learns wide pairs when the features allow it.
# * 12 views (the tiny set), 275 steps: inlier ratio 0.57 -> 0.71, coarse match cross-entropy 2.73 -> 1.05,
#   confidence BCE 0.58 -> 0.19, rotation error 64 -> 42 deg: a dozen views it memorises (with the GT match loss
#   alone at lr 1e-3: cross-entropy 1.70 -> 0.67, inlier ratio 0.60 -> 0.67).
# * Beside it, the shipped model's plan inlier ratio per bin (0-30 / 30-60 / 60-90 / 90-120 / 120-180 deg, 16 pairs
#   each, benchmarks/diag_confidence_overlap.py --shards X --ycbv ''): on its own training views (data/wide/train)
#   0.92 / 0.81 / 0.70 / 0.39 / 0.31, on new views of the same objects (data/wide/train2) 0.86 / 0.82 / 0.75 / 0.44 /
#   0.34, on held-out objects (data/wide/val) 0.94 / 0.88 / 0.71 / 0.40 / 0.29.
# So above 90 deg the network underfits, it does not overfit: no gap between seen views, unseen views and unseen
# objects; six objects' wide pairs are out of reach at this budget while a dozen views are memorised; neither the
# learning rate nor the model size changes that, and oracle view-invariant features make them learnable. More views
# or objects (2026-12-17, configs/train_cpu_wide_more.yaml, train_cpu_wide_libero.yaml) cannot help; the wide pairs need features that survive the change of visible side, which
# this network does not build from the frozen XFeat / MobileNetV2 features. docs/tried/training.md ("Underfitting, not
# overfitting") has the reading.
base: ../train_cpu_wide_cont.yaml
run:
  dir: runs/overfit_wide6
  seed: 5
data:
  train: [data/overfit/cache]
  val: [data/overfit/cache]
  cache:
    curriculum: []
    bin_weights: [0.0, 0.0, 0.0, 1.0, 1.0]
    val_pairs: 64
train:
  init_from: src/cogpose/assets/cog_default.pt
  max_steps: 800
  lr: 2.0e-4
  warmup_steps: 20
  min_lr_ratio: 1.0
  ckpt_every: 100
  val_every: 200
  val_pairs: 64
