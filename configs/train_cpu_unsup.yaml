# Unsupervised COG on this 2-core CPU (paper Sec. 3.2 losses only): no GT pose and no GT correspondence enters
# any loss term; the GT pose of the synthetic pairs is read only by the monitoring metrics (rotation error, inlier
# ratio, validation). Shipped as src/cogpose/assets/cog_unsupervised.pt.
#
#   bash scripts/make_data.sh                                     # data/wide/{train,val} + their view caches
#   cogpose train --config configs/train_cpu_unsup.yaml           # add --resume after a stop
#   cogpose train --config configs/train_cpu_unsup.yaml --export src/cogpose/assets/cog_unsupervised.pt
#
# Against configs/train_cpu_wide.yaml (the supervised variant, shipped as cog_default): random initialisation
# (a warm start from cog_ship45 would smuggle in its GT-trained weights), the paper's Chamfer-RBF pose loss
# (supervised: false), the paper's pseudo confidence labels z = phi_cycl phi_pose phi_sem (conf_label: pseudo),
# no GT match loss (gamma_match: 0), and a longer small-rotation start of the curriculum (<= 30 deg for the first
# 1500 steps) because the Chamfer pose loss only has a useful basin near the right pose (paper's EM-like view:
# confidences and poses bootstrap each other, which needs pairs where the first poses are roughly right).
base: train_cpu_wide.yaml
run:
  dir: runs/cpu_unsup
  seed: 3
data:
  cache:
    # pair indices (batch 8): steps 0 / 1500 / 3500 / 6000
    curriculum: [[0, 30.0], [12000, 60.0], [28000, 90.0], [48000, 180.0]]
loss:
  supervised: false
  gamma_match: 0.0
  conf_label: pseudo
train:
  init_from: ""
  max_steps: 8000
  lr: 3.0e-4
  warmup_steps: 200
  val_every: 500
