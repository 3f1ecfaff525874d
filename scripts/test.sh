#!/usr/bin/env bash
# Sets up a fresh machine (protoc, the pinned onnxruntime library) and runs every test of the
# workspace. Tests build with the release profile: unoptimised candle is many times slower, and
# one profile shared with the main command keeps a cold build to a single pass.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup-ort.sh
cargo test --workspace --release --locked
