#!/usr/bin/env bash
# Re-creates the data of the label-free adaptation experiment (docs/ADAPTATION.md; nothing of it is in the repo):
# a domain the shipped checkpoint never saw: the built-in procedural objects (the checkpoint trained on real
# scanned meshes) rendered with 2.5x the depth noise and 2x the colour jitter of the training renders.
#   data/adapt/train  320 images: 20 procedural objects of the train split x 2 layouts x 8 cameras (unlabeled use:
#                     `cogpose adapt` ignores their poses)
#   data/adapt/val    264 images: the 11 held-out procedural objects (val split) x 2 layouts x 12 cameras
#   data/adapt/seq    480 images: the same 20 train-split objects, each filmed once along a camera path of 24
#                     frames, 5 deg of azimuth apart (a hand-held video; `cogpose adapt --max-gap` pairs nearby
#                     frames without knowing any pose)
# Every step skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DOMAIN="--meshes procedural --depth-noise 2.5 --colour-jitter 2.0"
$PY -m cogpose synth $DOMAIN --split train --out data/adapt/train --num-images 320 --views-per-object 16 \
    --views-per-scene 8 --images-per-shard 80 --seed 31
$PY -m cogpose synth $DOMAIN --split val --out data/adapt/val --num-images 264 --views-per-object 24 \
    --views-per-scene 12 --images-per-shard 48 --seed 41
$PY -m cogpose synth $DOMAIN --split train --out data/adapt/seq --num-images 480 --views-per-object 24 \
    --views-per-scene 24 --camera-step 5 --images-per-shard 96 --seed 51
$PY -m cogpose cache-views data/adapt/train data/adapt/val data/adapt/seq
