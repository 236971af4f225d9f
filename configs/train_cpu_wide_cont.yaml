# Continuing the shipped checkpoint's training (goal: train for the whole rotation range for as long as it keeps
# improving). The shipped run (configs/train_cpu_wide.yaml, 5060 steps) was still improving slowly at its end
# (validation median rotation error, paper pipeline, 200 pairs: 40.8 deg at step 500, 35.7 at step 5000), but its
# checkpoints were not kept, so this run warm-starts from the exported weights (a fresh Adam state) instead of
# resuming:
#   cogpose train --config configs/train_cpu_wide_cont.yaml            # add --resume after a stop
#   (to go on from the committed state: mkdir -p runs/cpu_wide_cont/checkpoints &&
#    cp state/cpu_wide_cont/last.pt runs/cpu_wide_cont/checkpoints/ && cogpose train --config ... --resume)
#   OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node 2 -m cogpose train \
#       --config configs/train_cpu_wide_cont.yaml
# Changes against train_cpu_wide.yaml: init_from the checkpoint it produced (checkpoints/cog_wide5060.pt); no
# curriculum (that run ended at 180 deg); half the peak lr (a continuation, not a new run), cosine over max_steps.
base: train_cpu_wide.yaml
run:
  dir: runs/cpu_wide_cont
  seed: 2
data:
  cache:
    curriculum: [[0, 180.0]]
# The exported checkpoint runs at the paper's 1024 fine / 256 coarse points by default, though trained on 512 / 128
# (the CPU budget: a step at 1024 / 256 takes ~5x as long, 2.3-2.9 s vs ~0.5 s on both cores). Measured 2026-12-16 (yardstick,
# default pipeline, 5 draws = 836 distinct pairs, share under 10 deg): 666 vs 655 pairs for 1024 / 256 vs 512 / 128
# (90-120 deg 127 vs 119 of 176), the untrained copy 651 vs 649 (more points help only the trained network, so the
# trained model is ahead of its untrained copy in every bin with 1024 / 256 and behind at 120-180 with 512 / 128);
# ycbv_real cross-scene pairs under 15 deg over 5 sampling seeds 33 / 40 either way; ~2.3x the time per pair.
export:
  inference: {n_fine: 1024, n_coarse: 256}
train:
  # the cog_default.pt shipped before this run (5060 steps of train_cpu_wide.yaml)
  init_from: checkpoints/cog_wide5060.pt
  max_steps: 6000
  lr: 1.0e-4
  warmup_steps: 50
  ckpt_every: 100
  val_every: 500
#
# Measured (2026-12-16): stopped at step 3047 of 6000 (24.4k pairs, 59 min on one thread beside other jobs) and
# exported as the new src/cogpose/assets/cog_default.pt; its resumable state is state/cpu_wide_cont/last.pt.
# Validation (paper pipeline, 200 pairs) median rotation error 32.6 / 40.7 / 37.2 / 34.2 / 35.7 / 38.4 deg at steps
# 500-3047 (noisy, no clear trend; the shipped run ended at 35.7). Yardstick (bench_wide.py, seed 0, 200 pairs):
# network alone share < 10 deg 0.51 vs 0.47 before (better in 4 of 5 bins); default pipeline 0.78 vs 0.81
# (90-120 deg 0.60 vs 0.65); ycbv_real cross-scene pairs under 15 deg 6 / 8 vs 4 / 8, ycbv_real AR 93.2 vs 92.4.
# Resumed to the end (2026-12-16; from state/cpu_wide_cont/last.pt, 53 min on one thread): validation
# 36.2 / 38.1 / 36.5 / 35.3 / 36.8 / 36.8 deg at steps 3500-6000, flat. Yardstick (default pipeline, share < 10 deg,
# seeds 0 / 1 / 2): 0.83 / 0.795 / 0.805 vs 0.83 / 0.80 / 0.81 for step 3047; network alone 0.485 vs 0.505 (seed 0);
# ycbv_real cross-scene 7 / 8 under 15 deg as before. Level: step 3047 stays the shipped checkpoint; the run is
# finished (the curve has flattened). docs/TRAINING.md has the confidence-overlap diagnosis that says why.
# Tried (2026-12-16), not kept: the wide pairs emphasised, to teach the confidences the overlap above 90 deg
# (warm start from the shipped step 3047, data.cache.bin_weights=[0.25,0.25,0.5,1.5,2.5], lr 1e-4, run dir
# runs/wide_focus): over 1000 steps the training inlier ratio stayed at 0.39-0.42 and the training rotation error at
# 78-83 deg (no learning on those pairs), the confidence-overlap AUC (benchmarks/diag_confidence_overlap.py) moved
# within noise (120-180 deg 0.59 -> 0.61, 60-90 deg 0.84 -> 0.80), and validation over all bins collapsed (median
# 36.8 -> 97.3 deg, share under 10 deg 0.23 -> 0.10): stopped at step ~1050.
