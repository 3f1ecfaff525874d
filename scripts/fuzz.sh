#!/usr/bin/env bash
# A long run of the seeded mutation fuzzer of runner/tests/fuzz.rs (the normal suite runs 300
# cases): SEEDS campaigns of CASES mutated TIFF/PNG inputs each, decoded in-process under a time
# limit and every tenth one through `cbem-run infer`. A failure names its case and seed; rerun
# it alone with CBEM_FUZZ_SEED=S CBEM_FUZZ_CASES=N cargo test --release -p cbem-runner --test fuzz.
#
#   bash scripts/fuzz.sh            # 10 seeds x 20000 cases (about 5 minutes on 2 cores)
#   SEEDS=100 CASES=50000 bash scripts/fuzz.sh
#
# Coverage-guided fuzzing (cargo fuzz / libFuzzer) needs a nightly toolchain, which this
# project's machines do not have; this script is the long run the suite's test stands for.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup-ort.sh
SEEDS="${SEEDS:-10}"
CASES="${CASES:-20000}"
cargo test --release --locked -p cbem-runner --test fuzz --no-run
for seed in $(seq 1 "$SEEDS"); do
    echo "fuzz: seed $seed, $CASES cases"
    CBEM_FUZZ_SEED="$seed" CBEM_FUZZ_CASES="$CASES" \
        cargo test --release --locked -p cbem-runner --test fuzz -q
done
echo "fuzz: $SEEDS seeds x $CASES cases, no failure"
