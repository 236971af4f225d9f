# Label-free, third stage: train_cpu_unsup_blind.yaml continued from its step 1700 with wider frame pairs.
# Its near pairs (max_index_gap 3, GT rotation median 22 deg) taught the network the near bins only: in the
# default pipeline it stayed behind the untrained copy at 60-180 deg (docs/TRAINING.md). Here the pairs are
# frames up to 8 apart in capture order (up to 80 deg of azimuth on the 10-deg camera paths of data/wide/video),
# still chosen without any pose, and a pseudo pose is accepted up to 90 deg of its own rotation (the estimate
# says how far apart the views are; no GT).
#   mkdir -p runs/cpu_unsup_video_wide/checkpoints
#   cp state/cpu_unsup_video/last.pt runs/cpu_unsup_video_wide/checkpoints/last.pt
#   cogpose train --config configs/train_cpu_unsup_blind_wide.yaml --resume
# Ran 2026-12-24 from step 1700 to 3108 (stopped; 26 minutes on one thread; state/cpu_unsup_video_wide/last.pt):
# 29 % of the pseudo poses accepted per batch (44-55 % at gap 3); validation (the network alone) at steps 2000 /
# 2500 / 3000 median 46.9 / 44.8 / 43.1 deg (40.0 at step 1700). In the default pipeline over five yardstick draws
# 623 vs 644 of 836 pairs under 10 deg for the untrained copy (sign test p 0.03; 120-180 deg 103 vs 121): behind,
# not shipped (docs/TRAINING.md).
base: train_cpu_unsup_blind.yaml
run:
  dir: runs/cpu_unsup_video_wide
data:
  cache:
    max_index_gap: 8
train:
  pseudo_pose: {enabled: true, min_score: 0.4, n_hypotheses: 128, polish: true, max_angle_deg: 90.0}
  max_steps: 4000
