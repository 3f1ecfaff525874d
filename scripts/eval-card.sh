#!/usr/bin/env bash
# The figures of a model card, for any model folder, on the sets the cards name: the held-out
# synthetic cities (city-a / b / c), the pairs rendered from the three held-out real views (exact
# ground truth), the tall-crown set, the bundled samples, the Middlebury sample, and the
# left-right consistency of the three held-out real pairs. Writes $OUT/card.md and
# $OUT/card.json; the sets themselves are made once, in $CARD_SETS (default runs/card-sets).
#
#   bash scripts/eval-card.sh models/default runs/card/default
#
# REAL_DATA (default ../shared/data) is the real imagery; it is only linked, never copied.
# CARD_ARGS (default empty) are extra runner flags for the evaluations at the runner's default
# settings (not the --scales 1 ones nor the left-right consistency): CARD_ARGS="--scales 1,1.5"
# measures another fusion scale on the same sets.
# The runner uses all cores unless RAYON_NUM_THREADS / --threads say otherwise: compare models
# measured under the same setting.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
MODEL="${1:?usage: eval-card.sh MODEL_DIR OUT_DIR}"
OUT="${2:?usage: eval-card.sh MODEL_DIR OUT_DIR}"
[ -f "$MODEL/model.json" ] || { echo "eval-card: no model.json in $MODEL" >&2; exit 2; }
SRC="$(cd "${REAL_DATA:-../shared/data}" && pwd)"
SETS="${CARD_SETS:-runs/card-sets}"
# shellcheck source=lib/real-pairs.sh
source scripts/lib/real-pairs.sh
prepare_real_training "$SRC"
CBEM=target/release/cbem
RUN=target/release/cbem-run

# the sets (each one's last pair, or its manifest, marks it written)
synth_set() { # folder marker synth-args...
    [ -f "$SETS/$1/$2" ] || "$CBEM" synth --out "$SETS/$1" "${@:3}"
}
synth_set test-a synth.json --pairs 12 --size 256 --seed 1001 --domain city-a
synth_set test-b synth.json --pairs 12 --size 256 --seed 2501 --domain city-b
synth_set test-c synth.json --pairs 12 --size 256 --seed 3001 --domain city-c
synth_set tall synth.json --pairs 6 --size 512 --seed 4242 --domain city-c \
    --tree-height 12,25 --tree-density 0.2
link_real_pairs "$SRC" "$SETS/real"
[ -f "$SETS/rendered/render.json" ] || "$CBEM" render --data "$SETS/real" --format folder \
    --only zval --per-view 4 --crop 512 --seed 11 --out "$SETS/rendered"

mkdir -p "$OUT"
ev() { # name data format extra-args...
    "$RUN" --json eval --model "$MODEL" --data "$1" --format "$2" "${@:4}" > "$OUT/$3.json"
}
read -r -a card_args <<< "${CARD_ARGS:-}"
evd() { # ev at the default settings, with CARD_ARGS
    ev "$@" ${card_args[@]+"${card_args[@]}"}
}
for d in a b c; do
    evd "$SETS/test-$d" us3d "city-$d" --lr-baseline --report "$OUT/city-$d.report.json"
    ev "$SETS/test-$d" us3d "city-$d-s1" --scales 1
done
evd "$SETS/rendered" us3d rendered --lr-baseline --report "$OUT/rendered.report.json"
ev "$SETS/rendered" us3d rendered-s1 --scales 1
evd "$SETS/tall" us3d tall
ev "$SETS/tall" us3d tall-s1 --scales 1
evd samples/city-c us3d samples
evd samples/middlebury-motorcycle-half folder middlebury
ev samples/middlebury-motorcycle-half folder middlebury-s1 --scales 1

# left-right consistency of the held-out real pairs, at the base scale
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
for l in "$SETS"/real/left/zval-*.tif; do
    n="$(basename "$l" .tif)"
    "$RUN" --json infer --model "$MODEL" --left "$l" --right "$SETS/real/right/$n.tif" --scales 1 \
        --out "$tmp/d.tif" --lr-mask "$tmp/m.tif" > "$OUT/lr-$n.json"
done

python3 - "$OUT" "$MODEL" <<'PY'
import glob, json, os, sys
out, model = sys.argv[1], sys.argv[2]
def load(name):
    return json.load(open(f"{out}/{name}.json"))
def pooled(name):
    p = load(name)["metrics"]["pooled"]
    return p["epe"], 100 * p["d1"], 100 * p["bad1"]
def stats(name, key):
    s = load(name)[key]
    return s["abs_err_sum"] / s["count"] if s["count"] else float("nan")
def auroc(name, lr=False):
    doc = json.load(open(f"{out}/{name}.report.json"))
    part = doc["lr_check"] if lr else doc["score"]
    return part["pooled"]["auroc"]
res, rows = {}, []
def row(set_, figure, value, fmt):
    res.setdefault(set_, {})[figure] = value
    rows.append(f"| {set_} | {figure} | {fmt} |")
for d in "abc":
    e, d1, b1 = pooled(f"city-{d}")
    row(f"city-{d}", "EPE / D1 % / bad1 %", [e, d1, b1], f"{e:.3f} / {d1:.2f} / {b1:.2f}")
    a, alr = auroc(f"city-{d}"), auroc(f"city-{d}", lr=True)
    row(f"city-{d}", "score AUROC (left-right check)", [a, alr], f"{a:.3f} ({alr:.3f})")
    row(f"city-{d}", "EPE at --scales 1", pooled(f"city-{d}-s1")[0], f"{pooled(f'city-{d}-s1')[0]:.3f}")
e, d1, b1 = pooled("rendered")
row("rendered", "EPE / D1 % / bad1 %", [e, d1, b1], f"{e:.3f} / {d1:.2f} / {b1:.2f}")
a, alr = auroc("rendered"), auroc("rendered", lr=True)
row("rendered", "score AUROC (left-right check)", [a, alr], f"{a:.3f} ({alr:.3f})")
h = stats("rendered", "highest")
row("rendered", "EPE at --scales 1 / highest 5 % EPE", [pooled("rendered-s1")[0], h],
    f"{pooled('rendered-s1')[0]:.3f} / {h:.2f}")
for name in ("tall", "tall-s1"):
    e, h, r = pooled(name)[0], stats(name, "highest"), stats(name, "raised")
    row(name, "EPE / highest 5 % / > 15 px above ground", [e, h, r], f"{e:.3f} / {h:.2f} / {r:.2f}")
e, d1, b1 = pooled("samples")
row("samples/city-c", "EPE / D1 % / bad1 %", [e, d1, b1], f"{e:.4f} / {d1:.2f} / {b1:.2f}")
e, d1, b1 = pooled("middlebury")
row("middlebury", "EPE / D1 % / bad1 %", [e, d1, b1], f"{e:.3f} / {d1:.2f} / {b1:.2f}")
row("middlebury", "EPE at --scales 1", pooled("middlebury-s1")[0], f"{pooled('middlebury-s1')[0]:.3f}")
lr = {}
for p in sorted(glob.glob(f"{out}/lr-*.json")):
    lr[os.path.basename(p)[3:-5]] = json.load(open(p))["lr_consistent"]
mean = sum(lr.values()) / len(lr)
row("held-out real pairs", "LR consistency (" + " / ".join(lr) + "), mean", [lr, mean],
    " / ".join(f"{v:.3f}" for v in lr.values()) + f", mean {mean:.3f}")
extra = os.environ.get("CARD_ARGS", "").strip()
md = f"model: {model}" + (f" (default-settings rows with {extra})" if extra else "") + "\n\n| set | figure | value |\n|---|---|---|\n" + "\n".join(rows) + "\n"
open(f"{out}/card.md", "w").write(md)
json.dump(res, open(f"{out}/card.json", "w"), indent=1)
print(md)
PY
