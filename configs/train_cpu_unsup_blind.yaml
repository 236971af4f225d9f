# Label-free to the end: the recipe of train_cpu_unsup.yaml (pseudo-pose self-training, no GT in any loss) with a
# pair sampler that reads no pose either. train_cpu_unsup.yaml (the shipped cog_unsupervised) still chose its pairs
# by GT-rotation bins and a GT-rotation curriculum; here
#   * data.cache.ignore_poses: any two views of an object, drawn uniformly; the batches carry no pose at all
#     (tests/test_adapt.py::test_label_free_pairs_do_not_depend_on_the_poses: identical batches with every pose
#     removed from the cache);
#   * stage 1 (this file): the paper's unsupervised losses (Chamfer-RBF pose loss, pseudo confidence labels, no
#     match loss), as train_cpu_unsup.yaml's steps 0-772: a 3-step check (2026-12-18) showed the random network's
#     pseudo poses scoring 0.18-0.19, none accepted at min_score 0.6, so pseudo-pose training cannot start cold;
#   * stage 2 (from the step where the pseudo poses verify; set train.pseudo_pose.enabled and the loss of
#     train_cpu_unsup.yaml): the curriculum is the estimator's own, a pair's pseudo pose is used only when it
#     verifies with score >= 0.6 and its own rotation is at most max_angle_deg (the estimate says the views are
#     near);
#   * random initialisation (warm starts only from label-free checkpoints; cog_unsupervised is not one).
# The validation split keeps its GT: it measures, it does not train. Not yet run to the end.
#   cogpose train --config configs/train_cpu_unsup_blind.yaml            # add --resume after a stop
# Stage 1 ran to step 514 (2026-12-18, 21 min on one thread beside other jobs; validation at step 500, the network
# alone: median 54.6 deg, 0.10 under 10 deg, against 61.5 / 0.125 at step 3); its resumable state is
# state/cpu_unsup_blind/last.pt:
#   mkdir -p runs/cpu_unsup_blind/checkpoints && cp state/cpu_unsup_blind/last.pt runs/cpu_unsup_blind/checkpoints/
#   cogpose train --config configs/train_cpu_unsup_blind.yaml --resume
base: train_cpu_unsup.yaml
run:
  dir: runs/cpu_unsup_blind
  seed: 5
data:
  cache:
    ignore_poses: true
    curriculum: null
loss:
  supervised: false
  gamma_match: 0.0
  conf_label: pseudo
train:
  init_from: ""
  pseudo_pose: {enabled: false, min_score: 0.6, n_hypotheses: 128, polish: true, max_angle_deg: 60.0}
  max_steps: 3000
