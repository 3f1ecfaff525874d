#!/usr/bin/env bash
# Benchmark-only peer environment: a Python venv at .peers-venv/ with OpenCV (StereoSGBM + ximgproc
# WLS), numpy and tifffile, used by peers/sgbm.py; with --torch also PyTorch and onnxruntime for
# peers/torch_core.py (the core network in PyTorch). Nothing in the Rust build or runtime uses it.
# Idempotent: re-running only (re)installs what is missing or at a different version.
#
#   scripts/setup-peers.sh            # then: .peers-venv/bin/python peers/sgbm.py --data DIR
#   scripts/setup-peers.sh --torch    # about 3 GB more: PyPI's Linux torch wheel brings the CUDA
#                                     # libraries with it, although the peer only runs on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.peers-venv
# Exact pins. OpenCV 4.x rather than the 5.x series pip also offers: 5.x moves StereoSGBM out of
# calib3d into a new module layout, and the 4.x API is the one OpenCV's tutorials describe.
PINS=(
  "opencv-contrib-python-headless==4.13.0.92"
  "numpy==2.4.6"
  "tifffile==2026.3.3"
)
# onnxruntime: the release of the runner's own library (scripts/setup-ort.sh), so that the peer's
# comparison is against the same engine
if [ "${1:-}" = "--torch" ]; then
  PINS+=("torch==2.13.0" "onnxruntime==1.31.1")
fi

# shellcheck source=lib/venv.sh
source scripts/lib/venv.sh
make_venv "$VENV"

if "$VENV/bin/python" - "${PINS[@]}" <<'PYEOF'
import sys
from importlib.metadata import version, PackageNotFoundError
for pin in sys.argv[1:]:
    name, want = pin.split("==")
    try:
        if version(name).split("+")[0] != want:
            sys.exit(1)
    except PackageNotFoundError:
        sys.exit(1)
PYEOF
then
  echo "$VENV already has ${PINS[*]}"
else
  "$VENV/bin/python" -m pip install --disable-pip-version-check -q "${PINS[@]}"
fi
"$VENV/bin/python" -c 'import cv2, numpy, tifffile; cv2.ximgproc.createDisparityWLSFilter; print("cv2", cv2.__version__, "numpy", numpy.__version__, "tifffile", tifffile.__version__)'
if [ "${1:-}" = "--torch" ]; then
  "$VENV/bin/python" -c 'import torch, onnxruntime; print("torch", torch.__version__, "onnxruntime", onnxruntime.__version__)'
fi
