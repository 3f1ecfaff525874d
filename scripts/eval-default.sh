#!/usr/bin/env bash
# Evaluates a routine's models (default: runs/default) on the held-out synthetic pairs of the
# three domains with the onnxruntime runner, next to OpenCV SGBM / SGBM + WLS (a benchmark-only
# Python peer, set up by scripts/setup-peers.sh) and a constant-zero prediction, and writes
# $OUT/results.md and $OUT/results.json.
#   MODEL=<folder> to evaluate another model folder in place of $OUT/model (e.g. models/default)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${1:-runs/default}"
MODEL="${MODEL:-$OUT/model}"
RUN=target/release/cbem-run
bash scripts/setup-peers.sh >/dev/null
mkdir -p "$OUT/eval"
for dom in a b c; do
    data="$OUT/data/test-$dom"
    "$RUN" --json eval --model "$MODEL" --data "$data" --format us3d \
        --report "$OUT/eval/report-$dom.json" > "$OUT/eval/model-$dom.json"
    "$RUN" --json eval --model "$MODEL" --data "$data" --format us3d --scales 1 \
        > "$OUT/eval/single-$dom.json"
    "$RUN" --json eval --model "$MODEL" --data "$data" --format us3d --scales 1 --no-score-votes \
        > "$OUT/eval/plain-$dom.json"
    "$RUN" --json eval --model "$MODEL" --data "$data" --format us3d --scales 1 --wmf-radius 0 \
        --report "$OUT/eval/report-single-$dom.json" > "$OUT/eval/nofilter-$dom.json"
    "$RUN" --json eval --model "$MODEL" --data "$data" --format us3d --scales 1 --lr-fill \
        > "$OUT/eval/lrfill-$dom.json"
    "$RUN" --json eval --model "$OUT/model-core" --data "$data" --format us3d --scales 1 --wmf-radius 0 \
        > "$OUT/eval/core-$dom.json"
    target/release/cbem baseline --data "$data" --format us3d --dmax 64 --json \
        > "$OUT/eval/zero-$dom.json"
    .peers-venv/bin/python peers/sgbm.py --data "$data" --dmax 64 --pad \
        --json "$OUT/eval/sgbm-$dom.json" > /dev/null
    first=$(ls "$data"/*_LEFT_RGB.tif | head -n 1)
    "$RUN" infer --model "$MODEL" --left "$first" --right "${first/_LEFT_RGB/_RIGHT_RGB}" \
        --out "$OUT/eval/disparity-$dom.tif" --score "$OUT/eval/score-$dom.tif" \
        --preview "$OUT/eval/preview-$dom.png" > /dev/null
done
python3 - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
def load(p):
    return json.load(open(p))
def m(doc):
    p = doc.get("metrics", doc)["pooled"]
    return p["epe"], 100 * p["d1"], 100 * p["bad1"]
names = {"a": "city-a (training domain, held out)", "b": "city-b (CBEM's labelled domain, held out)",
         "c": "city-c (unseen by every step)"}
rows, res = [], {}
for d in "abc":
    e = f"{out}/eval"
    model, core, zero = load(f"{e}/model-{d}.json"), load(f"{e}/core-{d}.json"), load(f"{e}/zero-{d}.json")
    nofilter, lrfill = load(f"{e}/nofilter-{d}.json"), load(f"{e}/lrfill-{d}.json")
    plain, single = load(f"{e}/plain-{d}.json"), load(f"{e}/single-{d}.json")
    sg = load(f"{e}/sgbm-{d}.json")
    rep = load(f"{e}/report-{d}.json")
    auroc = rep["score"]["pooled"]["auroc"]
    auroc_single = load(f"{e}/report-single-{d}.json")["score"]["pooled"]["auroc"]
    r = {
        "core at scales 1 and 2 fused by the post-filter, votes weighted by CBEM (the default)": m(model),
        "scale 1 only (--scales 1): post-filter, votes weighted by CBEM": m(single),
        "scale 1, post-filter with plain votes (--scales 1 --no-score-votes)": m(plain),
        "scale 1, post-filter with --lr-fill": m(lrfill),
        "scale 1, no post-filter (the graph's output)": m(nofilter),
        "core alone, no post-filter": m(core),
        "SGBM": (sg["sgbm"]["filled"]["epe"], sg["sgbm"]["filled"]["d1_pct"], sg["sgbm"]["filled"]["bad1_pct"]),
        "SGBM + WLS": (sg["sgbm_wls"]["filled"]["epe"], sg["sgbm_wls"]["filled"]["d1_pct"], sg["sgbm_wls"]["filled"]["bad1_pct"]),
        "constant zero": m(zero),
    }
    res[d] = {"metrics": r, "auroc": auroc, "auroc_single_unfiltered": auroc_single}
    for k, (a, b, c) in r.items():
        rows.append(f"| {names[d]} | {k} | {a:.3f} | {b:.2f} | {c:.2f} |")
    if auroc is not None:
        rows.append(f"| {names[d]} | CBEM score AUROC (error > 1 px), default output | {auroc:.3f} | | |")
        rows.append(f"| {names[d]} | CBEM score AUROC, scale 1 unfiltered output | {auroc_single:.3f} | | |")
md = "| test pairs (12 x 256^2 each) | method | EPE px | D1 % | bad1 % |\n|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
open(f"{out}/results.md", "w").write(md)
json.dump(res, open(f"{out}/results.json", "w"), indent=1)
print(md)
PY
