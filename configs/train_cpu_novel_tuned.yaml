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
