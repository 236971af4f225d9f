# Learned point descriptor, geometry + appearance, with the frozen feature kept beside the learned one (skip_in:
# cosine = (w^2 cos_xfeat + cos_learned) / (w^2 + 1), w learned from 2): PPF edge convolutions over the points, fused with the frozen
# xfeat_mnv2 features (cogpose.features.point_descriptor), trained with multi-positive InfoNCE on GT
# correspondences of the wide-baseline recipe's training renders (scripts/make_data.sh), wide bins weighted x2.
#   python -m cogpose.train.descriptor --config configs/descriptor/fused_skip.yaml
train_caches: [data/wide/train/cache_xfeat_mnv2]
val_cache: data/wide/val/cache_xfeat_mnv2
val_shards: data/wide/val
out: runs/desc_fused_skip
steps: 3000
batch_pairs: 8
n_points: 512
lr: 0.001
tau: 0.07
pos_radius: 0.05
bin_weights: [1.0, 1.0, 1.0, 2.0, 2.0]
val_every: 250
val_per_bin: 24
ckpt_every: 50
model:
  d_in: 192
  skip_in: 2.0
