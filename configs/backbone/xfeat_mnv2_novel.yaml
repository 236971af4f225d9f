# Fine-tune the late layers of the default xfeat_mnv2 backbone (as configs/backbone/xfeat_mnv2_tune.yaml) on the
# crops the novel views give it: the query masked, the reference rendered by the query's camera under the GT pose
# turned by up to 30 deg (a tenth keep their own masked crop); multi-positive InfoNCE on the GT correspondences,
# wide bins weighted x2, from cached early activations (cogpose.train.novel_tune).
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
