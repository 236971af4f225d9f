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
