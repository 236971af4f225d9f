# The shipped network fine-tuned on the novel views' inputs as the backbone of (a + f) describes them
# (state/backbone_novel, cogpose.train.novel_tune: the backbone's late layers trained on the crops the novel views
# give it). train_cpu_novel.yaml with one change: both views of every pair are described by that backbone, for the
# network's input as for the novel views; the same pair list (seed 0), recipe and warm start, so that its
# checkpoint cog_novel is the control. The pairs are written once (~12 minutes on one thread):
#   cogpose cache-views data/wide/val --novel-pairs 400 --finetuned state/backbone_novel/backbone.pt
#   cogpose cache-views data/wide/train --novel-pairs 4000 --finetuned state/backbone_novel/backbone.pt
#   cogpose train --config configs/train_cpu_novel_tuned.yaml                  # add --resume after a stop
#   cogpose train --config configs/train_cpu_novel_tuned.yaml --export PATH
base: train_cpu_novel.yaml
run:
  dir: runs/cpu_novel_tuned
data:
  train: [data/wide/train/pairs_xfeat_mnv2+novel+backbone_novel]
  val: [data/wide/val/pairs_xfeat_mnv2+novel+backbone_novel]
backbone:
  name: xfeat_mnv2
  finetuned: state/backbone_novel/backbone.pt   # stored in the exported checkpoint: the estimator builds it so
#
# Measured (2026-12-25): 2000 steps in 34 minutes on one thread beside one other job, exported as
# checkpoints/cog_novel_tuned.pt (the backbone's weights inside it). Training rotation error of the network alone
# 51.2 -> 47.9 deg, plan inlier ratio 0.55 -> 0.58 (per 400 steps; cog_novel 53.0 -> 46.5, 0.52 -> 0.57); validation
# median 26.8 / 22.0 / 23.4 / 21.5 deg at steps 500-2000. Yardstick wide bins, five draws pooled (372 pairs): the
# network alone 176 vs 171 for cog_novel (p 0.58), with the robust solve 201 vs 198 for the shipped network given the
# same inputs (p 0.65), the default pipeline 254 vs 260 (p 0.35); ycbv_real cross-scene 19 vs 22 of 40. Not kept (docs/FEATURES.md, "The network trained
# on its novel-view inputs").
