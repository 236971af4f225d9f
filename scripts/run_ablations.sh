#!/usr/bin/env bash
# The correspondence ablation at CPU scale (docs/ABLATIONS.md): each variant trained with the same short
# unsupervised recipe (configs/ablations/cpu_short.yaml), then the network alone (pipeline=paper) on the 0-30 and
# 30-60 deg bins of the wide-baseline yardstick. Resumable: finished runs and per-pair records are kept.
#   bash scripts/run_ablations.sh                  # the five correspondence modes (paper Tab. 4, full losses)
#   VARIANTS="C4-1s C4-2s C4-4s C4-8s" bash scripts/run_ablations.sh   # Sinkhorn iterations (paper Tab. 5)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
VARIANTS=${VARIANTS:-"A4 S4 U4 C4 D4"}
STEPS=${STEPS:-300}          # train.max_steps of every variant (cpu_short.yaml: 300)
RUNS=${RUNS:-runs/ablations}
OUT=${OUT:-out/ablations}
methods=""
for v in $VARIANTS; do
    delta=$(ls configs/ablations/${v}_*.yaml | head -1)
    run=$RUNS/$v
    if [ ! -f $run/final.pt ]; then
        $PY -m cogpose train --config configs/train_cpu_unsup.yaml --config configs/ablations/cpu_short.yaml \
            --config "$delta" --run-dir $run train.progress=false train.threads=1 train.max_steps=$STEPS --resume
        $PY -m cogpose train --config configs/train_cpu_unsup.yaml --run-dir $run --export $run/final.pt
    fi
    methods="$methods,cog@$run/final.pt:pipeline=paper"
done
$PY benchmarks/bench_wide.py --shards data/wide/val --per-bin 40 --bins 0-30,30-60 --ycbv '' --threads 1 \
    --out $OUT --methods "cog_untrained:pipeline=paper${methods}"
