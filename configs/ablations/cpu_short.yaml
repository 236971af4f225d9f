# The CPU-scale recipe of the correspondence ablation (paper Tab. 4 / Tab. 5): the label-free CPU recipe as it
# trains from step 772 on (configs/train_cpu_unsup.yaml: pseudo-pose self-training, no GT in any loss, random
# init, view cache) for a fixed, short budget, so that every variant gets the same data, steps and seed. Layer an
# ablation delta on top:
#
#   cogpose train --config configs/train_cpu_unsup.yaml --config configs/ablations/cpu_short.yaml \
#       --config configs/ablations/A4_argmax_sem_cycl.yaml --run-dir runs/ablations/A4
#
# (scripts/run_ablations.sh runs the set and the yardstick on each.) 300 steps at batch 8 = 2,400 pairs, <= 30 deg
# then <= 60 deg pairs: ~1/2500 of the paper's 6M pairs; the table says so.
data:
  cache:
    curriculum: [[0, 30.0], [1600, 60.0]]
train:
  max_steps: 300
  warmup_steps: 40
  val_every: 100000   # no in-run validation: the yardstick evaluates the final checkpoint
  ckpt_every: 100
