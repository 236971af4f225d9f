#!/usr/bin/env bash
# Re-creates the data of the wide-baseline recipe and yardstick (nothing of it is in the repository):
#   data/wide/val    264 images: the 11 held-out validation meshes x 2 layouts x 12 cameras (the yardstick,
#                    benchmarks/bench_wide.py; ~3-6 CPU minutes)
#   data/wide/train  1376 images: the 86 training meshes x 2 layouts x 8 cameras (~16 CPU minutes)
#   data/wide/hard   only with HARD=1: the hard split of the yardstick, the same 11 held-out meshes at 0.6 x their
#                    size among up to 8 distractors, occluders in 90 % of the images (small, occluded masks; the
#                    can and the boxes are shape-symmetric but textured); 264 images, ~5 CPU minutes + caching
#   data/wide/side   only with SIDE=1: the same 11 held-out meshes seen from the side (camera elevation 3-20 deg),
#                    so that views from opposite azimuths share little surface: the pairs one reference cannot
#                    decide, on which the estimator's ambiguous flag is calibrated; 264 images, ~5 CPU minutes
#   data/wide/video  only with VIDEO=1: 1376 video-like frames of the 86 training meshes, one camera path of 16
#                    frames per mesh whose azimuth advances 10 deg per frame (the label-free recipe
#                    configs/train_cpu_unsup_blind.yaml pairs near frames by capture order); ~26 CPU minutes + caching
#   data/wide/train2 only with TRAIN2=1: 1376 more views of the same meshes, another seed, for the tried recipe
#                    configs/train_cpu_wide_more.yaml (not part of the shipped checkpoint; 7.5 minutes with
#                    --workers 2, 3 minutes of caching)
# and the per-view caches of points + frozen backbone features beside them (cogpose cache-views; ~5 minutes,
# 1.5 GB for train). ROLLED=1 adds the caches of the crops turned by 90 / 180 / 270 deg that the in-plane rotation
# search trains on (configs/train_cpu_wide_inplane.yaml; ~4 minutes and 1.5 GB each for train). NOVEL=1 adds the
# pair caches of the novel views' inputs (data/wide/{val,train}/pairs_xfeat_mnv2+novel, 400 / 4000 pairs:
# configs/train_cpu_novel.yaml; ~20 minutes and 3.5 GB for train).
# Every step skips what is already there, so an interrupted run just continues.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
M=../shared/meshes/train
$PY -m cogpose synth --meshes $M --split val --out data/wide/val --num-images 264 --views-per-object 24 \
    --views-per-scene 12 --images-per-shard 48 --seed 11 ${SYNTH_WORKERS:+--workers $SYNTH_WORKERS}
$PY -m cogpose synth --meshes $M --split train --out data/wide/train --num-images 1376 --views-per-object 16 \
    --views-per-scene 8 --images-per-shard 96 --seed 21 ${SYNTH_WORKERS:+--workers $SYNTH_WORKERS}
$PY -m cogpose cache-views data/wide/val data/wide/train
if [ "${ROLLED:-0}" = 1 ]; then
    for d in 90 180 270; do $PY -m cogpose cache-views data/wide/val data/wide/train --roll $d; done
fi
if [ "${NOVEL:-0}" = 1 ]; then
    $PY -m cogpose cache-views data/wide/val --novel-pairs 400
    $PY -m cogpose cache-views data/wide/train --novel-pairs 4000
fi
if [ "${TRAIN2:-0}" = 1 ]; then
    $PY -m cogpose synth --meshes $M --split train --out data/wide/train2 --num-images 1376 --views-per-object 16 \
        --views-per-scene 8 --images-per-shard 96 --seed 22 --workers 2
    $PY -m cogpose cache-views data/wide/train2
fi
if [ "${VIDEO:-0}" = 1 ]; then
    $PY -m cogpose synth --meshes $M --split train --out data/wide/video --num-images 1376 --views-per-object 16 \
        --views-per-scene 16 --camera-step 10 --images-per-shard 96 --seed 23 ${SYNTH_WORKERS:+--workers $SYNTH_WORKERS}
    $PY -m cogpose cache-views data/wide/video
fi
if [ "${SIDE:-0}" = 1 ]; then
    $PY -m cogpose synth --meshes $M --split val --out data/wide/side --num-images 264 --views-per-object 24 \
        --views-per-scene 12 --images-per-shard 48 --seed 13 --elevation 3,20 ${SYNTH_WORKERS:+--workers $SYNTH_WORKERS}
fi
if [ "${HARD:-0}" = 1 ]; then
    $PY -m cogpose synth --meshes $M --split val --out data/wide/hard --num-images 264 --views-per-object 24 \
        --views-per-scene 12 --images-per-shard 48 --seed 12 --mesh-scale 0.6 --max-distractors 8 --occluder-prob 0.9 \
        ${SYNTH_WORKERS:+--workers $SYNTH_WORKERS}
    $PY -m cogpose cache-views data/wide/hard
fi
