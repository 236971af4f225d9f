# Label-free to the end: the recipe of train_cpu_unsup.yaml (the paper's unsupervised losses, then pseudo-pose
# self-training; no GT in any loss) with a pair sampler that reads no pose either. train_cpu_unsup.yaml (the
# shipped cog_unsupervised) chose its pairs by GT-rotation bins and a GT-rotation curriculum; here
#   * the training views are video-like captures (data/wide/video, VIDEO=1 bash scripts/make_data.sh): each
#     training mesh filmed by one camera path of 16 frames whose azimuth advances 10 deg per frame
#     (cogpose synth --camera-step 10), as a hand-held capture would;
#   * data.cache.ignore_poses + max_index_gap: two frames of one capture at most max_index_gap frames apart (the
#     prior of a video: nearby frames see nearby viewpoints); the batches carry no pose at all
#     (tests/test_adapt.py::test_label_free_pairs_do_not_depend_on_the_poses: identical batches with every pose
#     removed from the cache);
#   * stage 1 (this file): the paper's unsupervised losses (Chamfer-RBF pose loss, pseudo confidence labels, no
#     match loss), as train_cpu_unsup.yaml's steps 0-772 on its <= 30 deg pairs; stage 2 (from the step where the
#     pseudo poses verify: train.pseudo_pose.enabled with the loss of train_cpu_unsup.yaml, and a wider gap) uses
#     a pair's pseudo pose only when it verifies with score >= 0.6 and its own rotation is at most max_angle_deg;
#   * random initialisation (warm starts only from label-free checkpoints; cog_unsupervised is not one).
# The validation split keeps its GT: it measures, it does not train.
#   VIDEO=1 bash scripts/make_data.sh                                   # data/wide/video + its view cache
#   cogpose train --config configs/train_cpu_unsup_blind.yaml           # add --resume after a stop
# Stage 1 (steps 0-772, 45 min on one thread beside other jobs, 2026-12-18): validation (200 pairs, all bins, the
# network alone) median 51.1 deg, 0.115 under 10 deg. Stage 2 steps 772-1700 (max_steps 3000 until step 1047,
# then 1700; 44-55 % of the pairs' pseudo poses accepted): validation at steps 1000 / 1500 / 1700 median 44.2 /
# 40.9 / 40.0 deg, 0.15 / 0.185 / 0.19 under 10 deg; 1700 steps, 2.3 hours of step + data time in all (one thread beside other
# jobs). Exported: cogpose train --config configs/train_cpu_unsup_blind.yaml --export PATH.
# The state at step 1700 is state/cpu_unsup_video/last.pt (to continue with a larger max_steps):
#   mkdir -p runs/cpu_unsup_video/checkpoints && cp state/cpu_unsup_video/last.pt runs/cpu_unsup_video/checkpoints/
#   cogpose train --config configs/train_cpu_unsup_blind.yaml --resume
# Tried first (2026-12-18, not kept): any two views of an object of data/wide/train (max_index_gap 0), 772 steps of
# stage 1. Those renders are independent cameras, so uniform pairs are wide: GT rotation median 127 deg, 3 % under
# 30 deg (benchmarks/diag_pseudo_pose.py, 96 pairs); after stage 1 no pseudo pose verified at 0.6 in stage 2
# (pseudo_score 0.13-0.18 per batch), and those scoring >= 0.5 were all wrong. docs/TRIED.md.
base: train_cpu_unsup.yaml
run:
  dir: runs/cpu_unsup_video
  seed: 5
data:
  train: [data/wide/video]
  cache:
    ignore_poses: true
    max_index_gap: 3
    curriculum: null
loss:
  # stage 2 (from step 772): the terms of train_cpu_unsup.yaml's second stage; with pseudo_pose they read the
  # verified pseudo pose, never a GT pose (tests/test_view_cache.py::test_pseudo_pose_self_training_reads_no_gt).
  # Steps 0-772 ran with supervised: false, gamma_match: 0.0, conf_label: pseudo, pseudo_pose.enabled: false.
  supervised: true
  gamma_match: 1.0
  conf_label: gt_overlap
train:
  init_from: ""
  # min_score 0.4 (train_cpu_unsup.yaml: 0.6): on 48 pairs of this sampler with the step-772 network
  # (benchmarks/diag_pseudo_pose.py --max-gap 3; GT read for that measurement only) 0.4 accepts 50 % with 92 %
  # under 10 deg, 0.6 only 8 % (all right)
  pseudo_pose: {enabled: true, min_score: 0.4, n_hypotheses: 128, polish: true, max_angle_deg: 60.0}
  # 3000 until step 1047; 1700 from there (the cosine schedule re-reads it on resume: the learning rate drops
  # at step 1057, docs/images/training_curves_cpu_unsup_blind.png) to fit the CPU time of 2026-12-18 (stage 2
  # steps took 4-8 s on this 2-core machine beside other jobs)
  max_steps: 1700
