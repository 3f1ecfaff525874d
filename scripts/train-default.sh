#!/usr/bin/env bash
# Reproduces models/synthetic (the default model until stop 29, and the first link of the chain
# that makes models/default: this, then scripts/train-real.sh, then scripts/train-mixed.sh): the `small` cascade trained with the paper's three-step routine on
# the synthetic generator, then evaluated next to OpenCV SGBM on held-out pairs of three domains.
#
#   core      unsupervised, 160 city-a pairs (seed 1), preset small (2400 steps, crop 128, batch 4)
#   cbem      24 labelled city-b pairs (seed 2001): another sensor, sun and city
#   finetune  CBEM-masked, on the city-a pairs again (early stop on their validation tenth)
#
# Every step resumes where it stopped: run the script again after a kill. Outputs go to
# runs/default/ (DEFAULT_OUT to change); the model folder is runs/default/model.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${DEFAULT_OUT:-runs/default}"
bash scripts/setup-ort.sh
cargo build --release --locked -p cbem -p cbem-runner
CBEM=target/release/cbem
D="$OUT/data"
synth() { # folder pairs seed domain
    if [ ! -f "$D/$1/synth.json" ]; then
        "$CBEM" synth --out "$D/$1" --pairs "$2" --size 256 --seed "$3" --domain "$4"
    fi
}
synth train 160 1 city-a
synth labelled-b 24 2001 city-b
synth test-a 12 1001 city-a
synth test-b 12 2501 city-b
synth test-c 12 3001 city-c
start=$(date +%s)
"$CBEM" train --stages core,cbem,finetune --preset small --seed 1 \
    --data "$D/train" --labelled "$D/labelled-b" --out "$OUT/run" --export "$OUT/model"
# the core alone, for the ablation
"$CBEM" export --run "$OUT/run/core" --out "$OUT/model-core"
echo "routine: $(( $(date +%s) - start ))s this session"
bash scripts/eval-default.sh "$OUT"
