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
#
# Tried recipes (runs/cpu_unsup) and what the trainer's diagnostics said:
# * steps 0-772, the paper's losses as written (Chamfer-RBF pose loss, pseudo confidence labels, no match loss),
#   <= 30 deg pairs: the confidences did learn where the overlap is (ROC-AUC of the fine confidences against the GT
#   overlap, benchmarks/diag_pseudo_labels.py, 0-30 deg val pairs: 0.59 untrained -> 0.87 at step 500), but the
#   pose did not: the network's training rotation error went from 35 to 30 deg on pairs whose GT rotation is
#   under 30 deg, i.e. no better than the identity, and the validation median was 47.6 deg at step 500. The pose
#   loss reaches the matching only through the soft Umeyama solve, a weak path in a few hundred CPU steps (the
#   supervised recipe needed a GT match loss to start learning at all, configs/train_cpu_ship.yaml).
# * from step 772: pseudo-pose self-training (train.pseudo_pose): the estimator's own hypotheses + verification,
#   run on the current network's plans with no GT, give a pose per pair (the untrained network's plans already
#   give <10 deg poses on 95 % of the 0-30 deg yardstick pairs through that step); pairs it verifies with a score
#   >= min_score get that pose as the target of the point-wise pose loss, the plan's match loss and the overlap
#   labels. This is the paper's EM-like idea (pseudo labels from the current model, Sec. 3.2) carried from the
#   confidences to the pose; no GT pose or correspondence enters any loss (test_view_cache.py checks it).
base: train_cpu_wide.yaml
run:
  dir: runs/cpu_unsup
  seed: 3
data:
  cache:
    # pair indices (batch 8): steps 0 / 1200 / 1800 / 2300 (steps 0-772 ran with [[0, 30], [12000, 60], ...])
    curriculum: [[0, 30.0], [9600, 60.0], [14400, 90.0], [18400, 180.0]]
loss:
  # steps 0-772: supervised: false, gamma_match: 0, conf_label: pseudo (the paper's unsupervised losses); from
  # step 772 the same terms read the pseudo pose instead (train.pseudo_pose), never a GT pose
  supervised: true
  gamma_match: 1.0
  conf_label: gt_overlap
train:
  init_from: ""
  # min_score 0.6: on 96 training pairs <= 60 deg, the stage-1 network's pseudo poses (with the ICP polish) had a
  # median error of 12.7 deg over all pairs, and 4.0 deg (62 % < 10 deg) over the 39 % with a score >= 0.6
  # (0.35: 88 % accepted, median 12.0 deg; 0.65: 24 %, 2.6 deg); errors there are not symmetry-aware, so the
  # true ones are lower. (Steps 772-839 ran with min_score 0.35 and no polish; discarded, restarted at 772.)
  pseudo_pose: {enabled: true, min_score: 0.6, n_hypotheses: 128, polish: true}
  max_steps: 3000   # steps 0-772 ran with max_steps 8000 (cosine schedule)
  lr: 3.0e-4
  warmup_steps: 200
  val_every: 500
