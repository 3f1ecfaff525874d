#!/usr/bin/env bash
# Benchmark-only peer environment: a Python venv at .peers-venv/ with OpenCV (StereoSGBM + ximgproc
# WLS), numpy and tifffile, used by peers/sgbm.py. Nothing in the Rust build or runtime uses it.
# Idempotent: re-running only (re)installs what is missing or at a different version.
#
#   scripts/setup-peers.sh            # then: .peers-venv/bin/python peers/sgbm.py --data DIR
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

# shellcheck source=lib/venv.sh
source scripts/lib/venv.sh
make_venv "$VENV"

if "$VENV/bin/python" - "${PINS[@]}" <<'PYEOF'
import sys
from importlib.metadata import version, PackageNotFoundError
for pin in sys.argv[1:]:
    name, want = pin.split("==")
    try:
        if version(name) != want:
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
