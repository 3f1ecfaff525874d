#!/usr/bin/env bash
# Builds a portable cbem-run folder: the release binary, the onnxruntime shared library next to it
# (where cbem-run looks last, after --ort-lib, ORT_DYLIB_PATH and the checkout's .ort/), and a model
# folder, so that it runs on another machine of the same OS and architecture with nothing else
# installed (glibc and the C++ runtime onnxruntime links against are assumed, as on any desktop or
# server Linux).
#
# usage: scripts/bundle.sh OUT_DIR [--model DIR]
#   --model DIR   model folder to ship (default: models/default if present, else models/tiny)
set -euo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
out=""
model=""
while [ $# -gt 0 ]; do
    case "$1" in
        --model) model="${2:?--model needs a folder}"; shift 2 ;;
        -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
        -*) echo "error: unknown option $1" >&2; exit 1 ;;
        *) [ -z "$out" ] || { echo "error: one OUT_DIR only" >&2; exit 1; }; out="$1"; shift ;;
    esac
done
[ -n "$out" ] || { echo "usage: scripts/bundle.sh OUT_DIR [--model DIR]" >&2; exit 1; }

if [ -z "$model" ]; then
    for m in "$root/models/default" "$root/models/tiny"; do
        if [ -f "$m/model.json" ]; then model="$m"; break; fi
    done
fi
[ -n "$model" ] && [ -f "$model/model.json" ] || {
    echo "error: no model folder (models/default, models/tiny) found; pass --model DIR" >&2; exit 1; }

lib="$(ls "$root"/.ort/libonnxruntime.so.* 2>/dev/null | head -n1 || true)"
[ -n "$lib" ] || { echo "error: no onnxruntime in $root/.ort; run scripts/setup-ort.sh first" >&2; exit 1; }

target="${CARGO_TARGET_DIR:-$root/target}"
(cd "$root" && cargo build -p cbem-runner --release --quiet)
bin="$target/release/cbem-run"
[ -x "$bin" ] || { echo "error: build produced no $bin" >&2; exit 1; }

# Build into a sibling and rename, so an interrupted run never leaves a half bundle under OUT_DIR.
mkdir -p "$(dirname "$out")"
tmp="$(mktemp -d "$(dirname "$out")/.bundle.XXXXXX")"
chmod 755 "$tmp"
trap 'rm -rf "$tmp"' EXIT
cp "$bin" "$tmp/cbem-run"
cp "$lib" "$tmp/"
ln -s "$(basename "$lib")" "$tmp/libonnxruntime.so"
mkdir -p "$tmp/models"
# The runner looks for models/default, then models/tiny, next to the executable.
cp -r "$model" "$tmp/models/default"
cat > "$tmp/README.txt" <<EOF
cbem-run portable bundle ($(uname -s) $(uname -m), onnxruntime $(basename "$lib" | sed 's/libonnxruntime.so.//'))

  ./cbem-run infer --left L.tif --right R.tif --out disp.tif [--score s.tif] [--preview p.png]
  ./cbem-run eval --data DIR --format us3d --report report.json
  ./cbem-run --help

The onnxruntime library next to cbem-run and the model in models/default are found automatically
from any working directory; nothing needs installing. Disparity is float32, -999 where invalid,
x_right = x_left - d, with the left view's GeoTIFF tags.
Model: $(basename "$model") ($(grep -o '"name": *"[^"]*"' "$model/model.json" | head -n1))
EOF
rm -rf "$out"
mv "$tmp" "$out"
trap - EXIT
echo "bundle -> $out"
