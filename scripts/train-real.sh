#!/usr/bin/env bash
# The paper's routine on real imagery: the shipped synthetic-trained model (models/synthetic) as
# the pretraining, then unsupervised core training on the real unlabelled WorldView-3 (US3D) and
# GaoFen-7 (WHU-Stereo) pairs of ../shared/data, CBEM on labelled pairs of another domain, and
# the CBEM-masked fine-tuning on the real pairs again. docs/DESIGN.md §6.1 says why each choice.
#
#   REAL_DATA=../shared/data bash scripts/train-real.sh     # outputs in runs/real/
#
# The imagery is never copied into the repository: runs/ is ignored and the data folder below
# holds symbolic links. Three pairs (one Jacksonville, one Omaha, one GaoFen-7) are held out for
# validation: their names sort last, and the trainer holds out the last tenth (rounded up: 3 of
# 21) of the sorted pairs. Every step resumes where it stopped: run the script again after a
# kill. RAYON_NUM_THREADS sets the thread count (all cores when unset).
#
# REAL_PRETRAIN_STEPS=600 puts the paper's supervised pretraining first: that many supervised
# steps from models/synthetic on synthetic pairs full of small tall objects (docs/DESIGN.md §6.3),
# from whose weights the real-pair training starts. Unset (0), the script reproduces
# models/real, which was trained without it; the model card compares the two. scripts/train-mixed.sh
# then trains models/default from models/real.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
SRC="$(cd "${REAL_DATA:-../shared/data}" && pwd)"
OUT="${REAL_OUT:-runs/real}"
# shellcheck source=lib/real-pairs.sh
source scripts/lib/real-pairs.sh
prepare_real_training "$SRC"
CBEM=target/release/cbem

D="$OUT/data/real"
link_real_pairs "$SRC" "$D"
if [ ! -f "$OUT/data/labelled-b/synth.json" ]; then
    "$CBEM" synth --out "$OUT/data/labelled-b" --pairs 24 --size 256 --seed 2001 --domain city-b
fi

STAGES=core,cbem,finetune
PRE=()
if [ "${REAL_PRETRAIN_STEPS:-0}" -gt 0 ]; then
    P="$OUT/data/pretrain"
    # the last pair of each set marks it written (names carry the seed)
    [ -f "$P/SYN_5001_047_LEFT_DSP.tif" ] || "$CBEM" synth --out "$P" --pairs 48 --size 256 \
        --seed 5001 --domain city-b --tree-height 8,30 --tree-density 0.12
    [ -f "$P/SYN_6001_111_LEFT_DSP.tif" ] || "$CBEM" synth --out "$P" --pairs 112 --size 256 \
        --seed 6001 --domain city-a --tree-height 6,25 --tree-density 0.18
    STAGES=pretrain,$STAGES
    PRE=(--pretrain-data "$P" --pretrain-steps "$REAL_PRETRAIN_STEPS")
fi

start=$(date +%s)
# Fine-tuning a trained core: a tenth of the synthetic run's learning rate, the appearance term
# at full resolution and the occlusion mask from the first step (both were on at the end of the
# synthetic run), vertical offsets of up to 1 px on top of the pairs' own parallax.
"$CBEM" train --stages "$STAGES" "${PRE[@]}" --preset small --seed 7 \
    --init models/synthetic --data "$D" --format folder \
    --steps "${REAL_STEPS:-1200}" --epoch-steps 100 --lr 2e-4 \
    --full-res-from 0 --occlusion-from 0 --vshift 1.0 \
    --labelled "$OUT/data/labelled-b" --out "$OUT/run" --export "$OUT/model" "$@"
"$CBEM" export --run "$OUT/run/core" --out "$OUT/model-core"
echo "train-real: $(( $(date +%s) - start ))s this session; per step over all sessions: $OUT/run/routine.json"
