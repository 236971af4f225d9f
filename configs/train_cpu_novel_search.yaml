# train_cpu_novel.yaml with the estimator's own inputs: the training pairs' references are described at the
# candidate rendering the novel-view search picks (cogpose cache-views --novel-mode search), not near the GT
# viewpoint, so the network sees what PoseEstimator(novel_views=True) gives it, wrong choices included.
#   cogpose cache-views data/wide/val --novel-pairs 200 --novel-mode search
#   cogpose cache-views data/wide/train --novel-pairs 1200 --novel-mode search      # ~3 s per reference, 300 of them
#   cogpose train --config configs/train_cpu_novel_search.yaml                       # add --resume after a stop
base: train_cpu_novel.yaml
run:
  dir: runs/cpu_novel_search
  seed: 7
data:
  train: [data/wide/train/pairs_xfeat_mnv2+novel-search]
  val: [data/wide/val/pairs_xfeat_mnv2+novel-search]
train:
  max_steps: 1000
  val_every: 500
#
# Measured (2026-12-25): 1000 steps in 15 minutes on one thread, exported as checkpoints/cog_novel_search.pt. Flat:
# the training rotation error of the network alone 89.0 -> 88.0 deg, plan inlier ratio 0.45 -> 0.46 (per 250 steps;
# the pairs include the search's wrong choices: 87 % of the references described at a rendering, not at
# themselves). Yardstick wide bins: the network alone 135 vs 134 of 303 pairs under 10 deg for the
# shipped network given the same inputs (seeds 0-3, p 1.0; docs/FEATURES.md). Not kept.
