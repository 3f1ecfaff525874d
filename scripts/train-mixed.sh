#!/usr/bin/env bash
# Reproduces models/default (since stop 34): models/real's core trained further on the real
# WorldView-3 / GaoFen-7 training pairs of ../shared/data, without ground truth, mixed one to one
# with crown-rich synthetic city-a pairs whose ground truth is kept (--w-gt 0.05: a small
# supervised term on those crops only, so that small tall objects are not smoothed away), then
# (since stop 34) 600 steps more of the same with a full-resolution refinement added
# (--full-refine 16, starting as the identity), then a CBEM with the left-right input trained on
# labelled pairs rendered from the real training views with exact ground truth (cbem render) and
# on synthetic city-b pairs. docs/DESIGN.md §6.1 says why.
#
#   REAL_DATA=../shared/data bash scripts/train-mixed.sh     # outputs in runs/mixed/
#
# The imagery is never copied into the repository: runs/ is ignored and the data folders below
# hold symbolic links. Held out from training, by names that sort last (the trainer holds out the
# last tenth of the sorted pairs, rounded up: 4 of 39): the three real pairs models/real held out
# and one synthetic pair. Every step resumes where it stopped: run the script again after a kill.
# RAYON_NUM_THREADS sets the thread count (all cores when unset). INIT (default models/real) is
# the core it starts from; models/real itself comes from scripts/train-real.sh. REFINE_INIT
# (default: the first run, $OUT/run) is where the refinement run starts; any other value skips the
# first run. The stop-34 files started from stop 31's shipped weights, which that first run
# reproduces (docs/DESIGN.md §6.1): `git archive d4ec236 models/default | tar -x -C /tmp/s31`,
# then REFINE_INIT=/tmp/s31/models/default.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
SRC="$(cd "${REAL_DATA:-../shared/data}" && pwd)"
OUT="${MIXED_OUT:-runs/mixed}"
INIT="${INIT:-models/real}"
REFINE_INIT="${REFINE_INIT:-$OUT/run}"
# shellcheck source=lib/real-pairs.sh
source scripts/lib/real-pairs.sh
prepare_real_training "$SRC"
CBEM=target/release/cbem

# the real pairs (REAL) and the training mix (MIX): the real ones linked into both
REAL="$OUT/data/real"
MIX="$OUT/data/mix"
link_real_pairs "$SRC" "$REAL" "$MIX"
SYN="$OUT/data/syn-crowns"
# the last pair of a set marks it written (names carry the seed); tall, dense tree crowns
[ -f "$SYN/SYN_6001_017_LEFT_DSP.tif" ] || "$CBEM" synth --out "$SYN" --pairs 18 --size 256 \
    --seed 6001 --domain city-a --tree-height 6,25 --tree-density 0.18
mkdir -p "$MIX/disp"
for l in "$SYN"/SYN_6001_*_LEFT_RGB.tif; do
    b="$(basename "$l" _LEFT_RGB.tif)"
    n="syn-${b#SYN_}"
    [ "$b" = SYN_6001_017 ] && n="yval-syn-6001_017" # sorts just before the real held-out pairs
    ln -sfn "$(realpath "$l")" "$MIX/left/$n.tif"
    ln -sfn "$(realpath "$SYN/${b}_RIGHT_RGB.tif")" "$MIX/right/$n.tif"
    ln -sfn "$(realpath "$SYN/${b}_LEFT_DSP.tif")" "$MIX/disp/$n.tif" # only these pairs have it
done

# CBEM's labelled pairs: 3 rendered crops per real training view, 24 synthetic city-b pairs
REN="$OUT/data/rendered"
[ -f "$REN/render.json" ] || "$CBEM" render --data "$REAL" --format folder --per-view 3 --crop 256 --seed 23 --out "$REN"
LABB="$OUT/data/labelled-b"
[ -f "$LABB/SYN_2001_023_LEFT_DSP.tif" ] || "$CBEM" synth --out "$LABB" --pairs 24 --size 256 --seed 2001 --domain city-b
LAB="$OUT/data/labelled"
mkdir -p "$LAB"
for f in "$REN"/REN_*.tif "$LABB"/SYN_*.tif; do
    case "$(basename "$f")" in REN_zval-*) continue ;; esac # never the held-out views
    ln -sfn "$(realpath "$f")" "$LAB/$(basename "$f")"
done

start=$(date +%s)
resume() { [ -f "$1/config.json" ] && echo --resume || true; }
mixed_train() { # out seed init extra-args...: the two core steps' shared schedule
    # shellcheck disable=SC2046
    "$CBEM" train --preset small --seed "$2" --init "$3" "${@:4}" --data "$MIX" --format folder \
        --steps 600 --epoch-steps 100 --lr 2e-4 --full-res-from 0 --occlusion-from 0 \
        --vshift 1.0 --w-gt 0.05 --out "$1" $(resume "$1")
}
# the first step only when the refinement starts from it
if [ "$REFINE_INIT" = "$OUT/run" ] && [ ! -f "$OUT/run/model.safetensors" ]; then
    mixed_train "$OUT/run" 13 "$INIT"
fi
[ -f "$OUT/run-refine/model.safetensors" ] || mixed_train "$OUT/run-refine" 14 "$REFINE_INIT" --full-refine 16
[ -f "$OUT/core-refine/core.onnx" ] || "$CBEM" export --run "$OUT/run-refine" --out "$OUT/core-refine"
if [ ! -f "$OUT/cbem-refine/cbem.safetensors" ]; then
    # shellcheck disable=SC2046
    "$CBEM" train-cbem --core "$OUT/core-refine" --labelled "$LAB" --format us3d --preset small \
        --lr-input --out "$OUT/cbem-refine" $(resume "$OUT/cbem-refine")
fi
# the model folder is assembled beside its place and moved in whole; a failed run leaves no part
trap 'rm -rf "$OUT/model.tmp"' EXIT
rm -rf "$OUT/model.tmp"
cp -r "$OUT/core-refine" "$OUT/model.tmp"
"$CBEM" export-cbem --run "$OUT/cbem-refine" --core-model "$OUT/model.tmp"
rm -rf "$OUT/model"
mv "$OUT/model.tmp" "$OUT/model"
echo "train-mixed: $(( $(date +%s) - start ))s this session; model in $OUT/model"
