# The shipped network fine-tuned on the inputs the novel views of the reference give it
# (PoseEstimator(novel_views=True), cogpose.features.novel_view): the query with its background blacked out, the
# reference described in a re-rendering near the query's viewpoint. The shipped cog_default.pt was trained on the
# frozen features of the views as captured; given the novel views untrained its plan already matches better at
# 90-180 deg (docs/FEATURES.md), and the masked-background control cost it 0.02-0.08 in the wide bins: here it learns
# these inputs. The pairs are written once (~25 minutes on one thread; cogpose.train.novel_pairs):
#   cogpose cache-views data/wide/val --novel-pairs 400
#   cogpose cache-views data/wide/train --novel-pairs 4000
#   cogpose train --config configs/train_cpu_novel.yaml                  # add --resume after a stop
#   cogpose train --config configs/train_cpu_novel.yaml --export PATH
# The whole-range recipe of the shipped checkpoint otherwise (train_cpu_wide_full.yaml: GT pose loss, 512 / 128
# points, every bin, the widest weighted 1.5 in the pair list), warm-started from it.
base: train_cpu_wide_full.yaml
run:
  dir: runs/cpu_novel
  seed: 6
data:
  train: [data/wide/train/pairs_xfeat_mnv2+novel]
  val: [data/wide/val/pairs_xfeat_mnv2+novel]
  cache:
    bin_weights: [1.0, 1.0, 1.0, 1.0, 1.0]   # each pair is an object of its own: the pair list sets the bins
export:
  # the network reads the novel views' inputs: PoseEstimator.from_pretrained(<this checkpoint>) renders them
  inference: {n_fine: 1024, n_coarse: 256, novel_views: true}
train:
  init_from: cog_default
  max_steps: 2000
  lr: 1.0e-4
  warmup_steps: 50
  ckpt_every: 100
  keep_last: 2
  val_every: 500
#
# Measured (2026-12-25): 2000 steps in 35 minutes on one thread beside other jobs, exported as
# checkpoints/cog_novel.pt (resumable state state/cpu_novel/last.pt). Training rotation error of the network alone
# 53.0 -> 46.5 deg, plan inlier ratio 0.52 -> 0.57 (per 400 steps); validation (200 of the val pairs, network alone)
# median 26.0 / 24.6 / 24.0 / 23.3 deg at steps 500-2000. Yardstick wide bins, five draws pooled (372 pairs, with the
# search's own renderings): the network alone 171 vs 165 under 10 deg for the shipped network given the same inputs
# (p 0.39), the default pipeline 252 vs 258 (p 0.38); ycbv_real cross-scene 14 vs 22 of 40 under 15 deg. Not kept
# (docs/FEATURES.md, "A network trained on these inputs").
