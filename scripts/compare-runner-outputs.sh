#!/usr/bin/env bash
# Behaviour check for refactorings of the runner: runs two cbem-run binaries (say, one built from
# main and one from a branch) on the bundled samples with both shipped models and a spread of
# options, and compares every output. Rasters and PNGs must be byte-identical; text and JSON
# reports must agree once timings, memory and paths are removed.
#   usage: bash scripts/compare-runner-outputs.sh OLD_CBEM_RUN NEW_CBEM_RUN [WORK_DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OLD=$(realpath "$1"); NEW=$(realpath "$2"); WORK=${3:-$(mktemp -d)}
cd "$ROOT"

outputs() {  # RUN OUT
    local run=$1 out=$2
    rm -rf "$out"; mkdir -p "$out"
    for left in samples/city-c/*_LEFT_RGB.tif; do
        local name right
        name=$(basename "${left%_LEFT_RGB.tif}"); right=${left/_LEFT_RGB/_RIGHT_RGB}
        "$run" --threads 2 infer --left "$left" --right "$right" --out "$out/$name.tif" \
            --score "$out/${name}_score.tif" --right-out "$out/${name}_right.tif" \
            --lr-mask "$out/${name}_lr.tif" --preview "$out/$name.png" > "$out/$name.txt"
        "$run" --threads 2 infer --left "$left" --right "$right" --out "$out/${name}_s1.tif" \
            --score "$out/${name}_s1_score.tif" --scales 1 --lr-fill --tile 128 --margin 64 > /dev/null
        "$run" --threads 2 infer --model models/tiny --left "$left" --right "$right" \
            --out "$out/${name}_tiny.tif" --score "$out/${name}_tiny_score.tif" --tile 96 --margin 32 \
            --preview "$out/${name}_tiny.png" > /dev/null
        "$run" --threads 2 infer --left "$left" --right "$right" --out "$out/${name}_r0.tif" \
            --wmf-radius 0 --no-score-votes --min-disp -40 --max-disp 24 > /dev/null
    done
    "$run" --threads 2 --json eval --data samples/city-c --format us3d --report "$out/eval_city.json" \
        --out-dir "$out/eval_city" > "$out/eval_city.stdout.json"
    if [ -d samples/middlebury-motorcycle-half ]; then
        "$run" --threads 2 --json eval --data samples/middlebury-motorcycle-half --format folder \
            --report "$out/eval_mb.json" --scales 1 > "$out/eval_mb.stdout.json"
    fi
    "$run" --threads 2 eval --model models/tiny --data samples/city-c --format us3d > "$out/eval_tiny.txt"
}

outputs "$OLD" "$WORK/old"
outputs "$NEW" "$WORK/new"
python3 - "$WORK/old" "$WORK/new" <<'PY'
import json, os, re, sys
a, b = sys.argv[1], sys.argv[2]
VOLATILE = re.compile(r'(_s$|_ms$|^ms|seconds|time|rss|mib|wall|path|dir|model$|left$|right$|threads)', re.I)
def strip(x):
    if isinstance(x, dict):
        return {k: strip(v) for k, v in x.items() if not VOLATILE.search(k)}
    if isinstance(x, list):
        return [strip(v) for v in x]
    return x
def report(p):
    t = open(p).read()
    try:
        return json.dumps(strip(json.loads(t)), sort_keys=True)
    except ValueError:
        t = re.sub(r'/\S+/', 'DIR/', t)
        return re.sub(r'[0-9.]+ ?(s|ms|MiB|GiB|Mpx/s)\b', 'T', t)
bad = []
files = sorted(os.path.relpath(os.path.join(d, f), a) for d, _, fs in os.walk(a) for f in fs)
for f in files:
    pa, pb = os.path.join(a, f), os.path.join(b, f)
    if not os.path.exists(pb):
        bad.append(f"missing {f}")
    elif f.endswith(('.json', '.txt')):
        if report(pa) != report(pb):
            bad.append(f"report differs: {f}")
    elif open(pa, 'rb').read() != open(pb, 'rb').read():
        bad.append(f"bytes differ: {f}")
print("\n".join(bad) if bad else f"IDENTICAL: {len(files)} files")
sys.exit(1 if bad else 0)
PY
