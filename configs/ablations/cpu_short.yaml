# The CPU-scale recipe of the correspondence ablation (paper Tab. 4 / Tab. 5): the unsupervised CPU recipe
# (configs/train_cpu_unsup.yaml: paper losses only, random init, view cache) for a fixed, short budget, so that
# every variant gets the same data, steps and seed. Layer an ablation delta on top:
#
#   cogpose train --config configs/train_cpu_unsup.yaml --config configs/ablations/cpu_short.yaml \
#       --config configs/ablations/A4_argmax_sem_cycl.yaml --run-dir runs/ablations/A4
#
# (scripts/run_ablations.sh runs the set and the yardstick on each.) 400 steps at batch 8 = 3,200 pairs, <= 30 deg
# then <= 60 deg pairs: ~1/470 of the paper's 1.5M-pair schedule; the table says so.
data:
  cache:
    curriculum: [[0, 30.0], [1600, 60.0]]
train:
  max_steps: 400
  warmup_steps: 40
  val_every: 100000   # no in-run validation: the yardstick evaluates the final checkpoint
  ckpt_every: 100
