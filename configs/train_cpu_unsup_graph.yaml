# Label-free, wide pairs from the capture itself: near pseudo poses averaged along each capture into targets for
# every pair of its frames (cogpose.train.pose_graph). The video recipe (train_cpu_unsup_blind.yaml) taught near
# frame pairs only; widening the frame gap (train_cpu_unsup_blind_wide.yaml) fed the wide pairs' own pseudo poses,
# too often wrong (behind the untrained copy). Here a wide pair's target is not its own estimate: it is composed
# from the capture's near edges, each frame placed by several of them (robust averaging), so it is right when the
# near estimates are, however far apart the two frames are. No pose is read anywhere:
#   * the edges: the step-1700 network of train_cpu_unsup_blind.yaml (label-free; exported as
#     checkpoints/cog_video1700.pt), the trainer's pseudo-pose estimator on frames at most 3 apart of one
#     recording (images // views_per_scene of data/wide/video), kept when they verify (score >= 0.4);
#   * targets for every ordered pair of the frames that at least 3 agreeing edges confirm;
#   * pairs drawn by the bins of the target's own rotation (bin_weights), the target as T_q_r.
# Build the targets (two processes side by side, ~26 minutes; resumable), then train:
#   for i in 0 1; do .venv/bin/python -m cogpose.train.pose_graph --cache data/wide/video/cache_xfeat_mnv2 \
#       --checkpoint checkpoints/cog_video1700.pt --out state/cpu_unsup_graph/targets.pt --threads 1 --part $i/2 & done; wait
#   .venv/bin/python -m cogpose.train.pose_graph --cache data/wide/video/cache_xfeat_mnv2 \
#       --checkpoint checkpoints/cog_video1700.pt --out state/cpu_unsup_graph/targets.pt --report
#   cogpose train --config configs/train_cpu_unsup_graph.yaml             # add --resume after a stop
# min_support 3 was chosen on the first 8 captures (GT read for that choice only, as the pseudo-pose thresholds
# were): 458 targets, 97 % under 10 deg (92 % at 90-120 deg), against 770 and 85 % with 2.
base: train_cpu_unsup_blind.yaml
run:
  dir: runs/cpu_unsup_graph
  seed: 6
data:
  cache:
    max_index_gap: 0
    pose_graph: state/cpu_unsup_graph/targets.pt
    bin_weights: [1.0, 1.0, 1.0, 1.0, 1.5]
train:
  init_from: checkpoints/cog_video1700.pt
  pseudo_pose: {enabled: false}
  max_steps: 3000
  lr: 1.0e-4
  warmup_steps: 50
  ckpt_every: 100
  keep_last: 2
  val_every: 500
export:
  inference: {n_fine: 1024, n_coarse: 256}
#
# Measured (2026-12-24): the build (two processes, 40 minutes beside other jobs): 9450 edges, 6132 verified, 3827 agree
# with the averaged poses; 12370 targets (monitoring only, `--report`: median error 1.6 / 2.1 / 2.7 / 3.5 / 4.1 deg and
# 0.91 / 0.81 / 0.74 / 0.70 / 0.68 under 10 deg in the GT bins 0-30 ... 120-180, 4408 / 3856 / 2402 / 1326 / 378
# targets; not symmetry-aware, so the training meshes' symmetric objects count as wrong). Training: 3000 steps in 35
# minutes on one thread beside other jobs; rotation error against the targets (the network alone) 46 -> 32 deg per
# 200 steps, match inlier ratio 0.56 -> 0.68; validation (network alone, GT, all five bins) flat, 0.09-0.11 under 10
# deg. Default pipeline at 1024 / 256 points, five yardstick draws pooled (bench_wide.py --seed S --ycbv '' --methods
# cog@cog_unsupervised, compare_wide.py): 663 vs 640 of 836 pairs under 10 deg for the untrained copy (63 / 40, sign
# test p 0.03; 30-60 deg p 0.04, 90-120 deg 128 vs 111, p 0.003), 663 vs 681 for the supervised default (p 0.08).
# ycbv_real AR 88.6 (the supervised default 91.8; the label-free checkpoint before, trained with GT-binned pairs, 87.6);
# its cross-scene pairs under 15 deg over sampling seeds 0-4 22 of 40 (untrained 5, the checkpoint before 1).
# Exported as src/cogpose/assets/cog_unsupervised.pt (0.1.0.dev7); resumable state state/cpu_unsup_graph/last.pt.
# ycbv_real AR over estimator seeds 0-4 (--option cog.seed=E): 88.6 / 90.8 / 90.7 / 91.7 / 92.8, mean 90.9; the
# supervised default 91.8 / 90.5 / 91.1 / 91.3 / 89.2, mean 90.8.
