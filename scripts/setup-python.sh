#!/usr/bin/env bash
# The Python package in a virtual environment: .venv-py/ with `pip install ./python` (maturin
# builds the extension from this checkout's workspace, sharing its target/ folder) and the pinned
# test dependencies of python/requirements-test.txt. Idempotent: re-running rebuilds the package
# (so that it matches the checkout) and leaves satisfied pins alone.
#
#   bash scripts/setup-python.sh && .venv-py/bin/python -c "import cbem; print(cbem.Model())"
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV=.venv-py
# shellcheck source=lib/venv.sh
source scripts/lib/venv.sh
make_venv "$VENV"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r python/requirements-test.txt
# --force-reinstall --no-deps: the package is rebuilt from this checkout even at an unchanged
# version number, and its dependencies stay the pinned ones above
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps ./python
echo "setup-python: $("$VENV/bin/python" -c 'import cbem, sys; print("cbem", cbem._native.VERSION, "in", sys.prefix)')"
