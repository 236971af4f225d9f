# Learned point descriptor, geometry only (d_in 0): PPF edge convolutions over the points, no image feature;
# otherwise the recipe of fused.yaml (cogpose.features.point_descriptor), trained with multi-positive InfoNCE on GT
# correspondences of the wide-baseline recipe's training renders (scripts/make_data.sh), wide bins weighted x2.
#   python -m cogpose.train.descriptor --config configs/descriptor/geom.yaml
train_caches: [data/wide/train/cache_xfeat_mnv2]
val_cache: data/wide/val/cache_xfeat_mnv2
val_shards: data/wide/val
out: runs/desc_geom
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
  d_in: 0
