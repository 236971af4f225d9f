# Fine-tune the late layers of the default xfeat_mnv2 backbone (as configs/backbone/xfeat_mnv2_tune.yaml) on the
# crops the novel views give it: the query masked, the reference rendered by the query's camera under the GT pose
# turned by up to 30 deg (a tenth keep their own masked crop); multi-positive InfoNCE on the GT correspondences,
# wide bins weighted x2 in the pool of pairs and again in each step's draw from it (8 / 11 of the steps' pairs at
# 90-180 deg), from cached early activations (cogpose.train.novel_tune).
#   python -m cogpose.train.novel_tune --config configs/backbone/xfeat_mnv2_novel.yaml
train_shards: [data/wide/train]
val_shards: data/wide/val
out: runs/backbone_novel
pairs: 2400
pairs_dir: data/wide/train/novel_acts
val_dir: data/wide/val/novel_acts
jitter_deg: 30.0
own_share: 0.1
steps: 2000
batch_pairs: 8
n_points: 384
lr: 0.0001
weight_decay: 0.0001
warmup: 50
tau: 0.07
pos_radius: 0.05
bin_weights: [1.0, 1.0, 1.0, 2.0, 2.0]
val_every: 100
val_per_bin: 24
ckpt_every: 50
#
# Measured (2026-12-25): activations of the 2400 + 120 pairs in 10 minutes (0.7 GB, data/wide/*/novel_acts), 2000
# steps in 17 minutes on one thread; validation (the 120 held-out pairs rendered the same way) 0.70 / 0.60 at
# 90-120 / 120-180 deg for the frozen backbone, 0.76 / 0.68 at the best step (1300, state/backbone_novel). With the
# novel views' search on the feature yardstick: 0.62 / 0.65 / 0.71 at 90-120 deg (seeds 5-7; frozen 0.58 / 0.58 /
# 0.72), 0.41 / 0.41 / 0.39 at 120-180 deg (0.41 / 0.41 / 0.33). Not a default (docs/FEATURES.md).
