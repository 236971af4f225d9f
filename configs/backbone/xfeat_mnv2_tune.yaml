# Fine-tune the late layers of the default xfeat_mnv2 backbone (XFeat block4 / block5 / fusion, MobileNetV2
# blocks 7-13) with multi-positive InfoNCE on GT correspondences of the wide-baseline recipe's training renders
# (scripts/make_data.sh), wide bins weighted x2, from cached early activations (cogpose.train.backbone_tune).
#   python -m cogpose.train.backbone_tune --config configs/backbone/xfeat_mnv2_tune.yaml
train_shards: [data/wide/train]
val_shards: data/wide/val
out: runs/backbone_tune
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
