#!/usr/bin/env bash
# Sets up a fresh machine (protoc, the pinned onnxruntime library, the Python package in
# .venv-py/) and runs every test: the workspace's, then the Python package's (pytest). Tests build with the release profile: unoptimised candle is many times slower, and
# one profile shared with the main command keeps a cold build to a single pass.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup-ort.sh
cargo test --workspace --release --locked
# the binaries the Python tests compare against (already built by the tests above)
cargo build --workspace --release --locked --bins
bash scripts/setup-python.sh
.venv-py/bin/pytest -q python/tests
