#!/usr/bin/env bash
# Runner benchmark (docs/DESIGN.md §8): s/Mpx and peak RSS of `cbem-run infer` at its default
# settings (scales 1 and 1.75), at the previous default --scales 1,2, with the seeded last-stage
# upscaled pass (--upscaled-pass last) and with --scales 1 on a
# SIZE x SIZE scene (default 2048) mirrored from the bundled sample pair, the default and
# --scales 1 with each 3-D convolution kernel forced (--conv3d cbem / onnxruntime, and
# cbem-bf16 where the binary has it: bf16 operands, or cbem where the CPU lacks them; the kernel
# column says which one each row ran: the default, auto, picks by instruction set), then the core graph
# alone on one whole 1024 px window, each the median of REPS runs (default 3) made side by side in
# this one invocation. Each configuration runs in its own process, so that its peak RSS is its own.
# The last column is the core graph's share of the inference time and the pixels it computed per
# scene pixel (tile margins, the mirrored run of a left-right CBEM, upscaled passes), from the
# report's breakdown (absent for an old binary without it).
#   CBEM_BENCH_SIZE=8192 for the memory-flatness check; MODEL=<folder> for another model;
#   CBEM_BENCH_OLD=<cbem-run binary> adds that build's rows next to this one's.
# With the PyTorch peer installed (scripts/setup-peers.sh --torch) it then prints, in the same run:
# the peer's parity with onnxruntime, the core graph's effective GFLOP/s on onnxruntime and on
# PyTorch (same input, same threads), and one training step of the small preset in PyTorch next
# to candle's (`cbem bench`).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
SIZE="${CBEM_BENCH_SIZE:-2048}"
REPS="${CBEM_BENCH_REPS:-3}"
MODEL="${MODEL:-models/default}"
bash scripts/setup-ort.sh >/dev/null
cargo build --release --locked -p cbem-runner >/dev/null 2>&1 || cargo build --release --locked -p cbem-runner
RUNS=(target/release/cbem-run)
[ -n "${CBEM_BENCH_OLD:-}" ] && RUNS+=("$CBEM_BENCH_OLD")
T="$(mktemp -d)"
trap 'rm -rf "$T"' EXIT
S=samples/city-c/SYN_3001_000
"${RUNS[0]}" dev mosaic --left "${S}_LEFT_RGB.tif" --right "${S}_RIGHT_RGB.tif" --size "$SIZE" \
    --out "$T/scene" >/dev/null
"${RUNS[0]}" dev mosaic --left "${S}_LEFT_RGB.tif" --right "${S}_RIGHT_RGB.tif" --size 1024 \
    --out "$T/win" >/dev/null
median() { python3 -c 'import statistics,sys; print("%.3f" % statistics.median(float(v) for v in sys.argv[1:]))' "$@"; }
row() { # label binary scene extra-args...
    local label="$1" bin="$2" scene="$3"; shift 3
    local secs=() rss=() kernel=""
    for _ in $(seq "$REPS"); do
        "$bin" --json infer --model "$MODEL" --left "${scene}_LEFT_RGB.tif" \
            --right "${scene}_RIGHT_RGB.tif" --out "$T/out.tif" "$@" > "$T/r.json"
        secs+=("$(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(r["timings"]["infer_ms"] / 1e3 / (r["width"] * r["height"] / 1e6))' "$T/r.json")")
        rss+=("$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["peak_rss_mib"])' "$T/r.json")")
        kernel="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1])).get("conv3d", "-"))' "$T/r.json")"
        # the last run's breakdown: the core graph's share of the time and pixels per scene pixel
        core="$(python3 -c 'import json,sys
r = json.load(open(sys.argv[1])); g = r.get("graphs")
print("%.0f %% / %.2fx" % (100 * g["core"]["ms"] / r["timings"]["infer_ms"], g["core"]["mpx"] / (r["width"] * r["height"] / 1e6)) if g else "-")' "$T/r.json")"
    done
    printf '%-44s %10s %12s %12s %16s\n' "$label" "$(median "${secs[@]}")" "$(median "${rss[@]}")" "$kernel" "$core"
}
printf '%-44s %10s %12s %12s %16s\n' "configuration (${SIZE}x${SIZE}, $REPS runs)" "s/Mpx" "peak MiB" "conv3d" "core time / px"
for bin in "${RUNS[@]}"; do
    tag=""; [ "$bin" != "${RUNS[0]}" ] && tag=" [old]"
    row "default$tag" "$bin" "$T/scene"
    if "$bin" infer --help | grep -q '1,1.75'; then
        row "--scales 1,2 (default until stop 28)$tag" "$bin" "$T/scene" --scales 1,2
    fi
    if [ -f "$MODEL/core_last.onnx" ] && "$bin" infer --help | grep -q upscaled-pass; then
        row "default, --upscaled-pass last$tag" "$bin" "$T/scene" --upscaled-pass last
    fi
    row "--scales 1$tag" "$bin" "$T/scene" --scales 1
    if "$bin" --help | grep -q -- --conv3d; then
        kernels=(cbem onnxruntime)
        "$bin" --help | grep -q cbem-bf16 && kernels+=(cbem-bf16)
        for k in "${kernels[@]}"; do
            row "default, --conv3d $k$tag" "$bin" "$T/scene" --conv3d "$k"
            row "--scales 1, --conv3d $k$tag" "$bin" "$T/scene" --scales 1 --conv3d "$k"
        done
    fi
    row "core graph + CBEM, one 1024 window$tag" "$bin" "$T/win" --scales 1 --wmf-radius 0 --tile 0
done

PY=.peers-venv/bin/python
if [ -x "$PY" ] && "$PY" -c 'import torch, onnxruntime' 2>/dev/null; then
    THREADS="${CBEM_BENCH_THREADS:-$(nproc)}"
    PEER=(env "$PY" peers/torch_core.py --threads "$THREADS")
    echo
    echo "PyTorch peer ($THREADS threads): parity with onnxruntime on a 256 crop"
    "${PEER[@]}" parity --model "$MODEL"
    echo "core graph alone on one ${CBEM_BENCH_WINDOW:-1024} px window, medians of $REPS (onnxruntime vs PyTorch)"
    "${PEER[@]}" bench --model "$MODEL" --size "${CBEM_BENCH_WINDOW:-1024}" --reps "$REPS" > "$T/peer.json"
    python3 - "$T/peer.json" <<'PYEOF'
import json, sys
r = json.load(open(sys.argv[1]))
print("%-44s %10s %12s" % ("engine", "s/Mpx", "GFLOP/s"))
for k in ("onnxruntime", "torch_contiguous", "torch_channels_last_3d"):
    print("%-44s %10.3f %12.1f" % (k, r[k]["s_per_mpx"], r[k]["gflop_per_s"]))
print("convolution GFLOP per Mpx: %.1f; onnxruntime / best PyTorch time: %.2f"
      % (r["gflop_per_mpx"], r["onnxruntime_vs_torch_best"]))
PYEOF
    echo "train step, small preset, crop 128, batch 4 (median of $REPS after a warm-up)"
    cargo build --release --locked -p cbem >/dev/null 2>&1 || cargo build --release --locked -p cbem
    RAYON_NUM_THREADS="$THREADS" target/release/cbem bench --presets small --iters "$REPS" | grep "train step"
    "${PEER[@]}" train --model "$MODEL" --iters "$REPS"
else
    echo "(PyTorch peer rows skipped: run scripts/setup-peers.sh --torch)"
fi
