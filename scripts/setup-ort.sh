#!/usr/bin/env bash
# Fetches the onnxruntime shared library that cbem-run loads at run time (ort's load-dynamic mode)
# into the project-local .ort/ folder, and installs protoc (candle-onnx's build script needs it).
#
# Idempotent: when .ort/ already holds the pinned file with the pinned hash, nothing is downloaded.
# The library comes from the official PyPI wheel because ort's own download host cannot be reached
# from the build machines; the file inside the wheel needs only system libraries and is identical
# across Python versions, so one pinned hash covers every host.
#
# Usage: scripts/setup-ort.sh        (from anywhere; paths are resolved from this script's location)
set -euo pipefail

ORT_VERSION="1.31.1"
LIB_NAME="libonnxruntime.so.${ORT_VERSION}"
# sha256 of onnxruntime/capi/libonnxruntime.so.1.31.1 from
# onnxruntime-1.31.1-cp311-cp311-manylinux_2_28_x86_64.whl (29352200 bytes).
LIB_SHA256="fc44112fbe06d7d689c57e11d3862031f64711007e4ee020f8eed5185fd2c1d3"

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="${ROOT}/.ort"

fail() {
    echo "setup-ort: error: $*" >&2
    exit 1
}

sha256_of() {
    sha256sum "$1" | cut -d' ' -f1
}

# --- protoc -------------------------------------------------------------------------------------
if command -v protoc >/dev/null 2>&1; then
    echo "setup-ort: protoc present ($(protoc --version))"
else
    command -v apt-get >/dev/null 2>&1 ||
        fail "protoc is missing and apt-get is not available; install protobuf-compiler or set PROTOC"
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then
        command -v sudo >/dev/null 2>&1 || fail "protoc is missing and installing it needs root (no sudo found)"
        SUDO="sudo"
    fi
    echo "setup-ort: installing protoc (protobuf-compiler) via apt-get"
    # Only refresh the package lists when a plain install fails: the lists are usually fresh enough
    # and apt-get update is slow.
    if ! $SUDO apt-get install -y -q protobuf-compiler >/dev/null 2>&1; then
        $SUDO apt-get update -q >/dev/null 2>&1 || fail "apt-get update failed; cannot install protoc"
        $SUDO apt-get install -y -q protobuf-compiler >/dev/null 2>&1 ||
            fail "apt-get install protobuf-compiler failed"
    fi
    command -v protoc >/dev/null 2>&1 || fail "protobuf-compiler installed but protoc is still not on PATH"
    echo "setup-ort: protoc installed ($(protoc --version))"
fi

# --- onnxruntime --------------------------------------------------------------------------------
link_lib() {
    # A relative symlink keeps .ort/ relocatable together with the checkout.
    ln -sfn "${LIB_NAME}" "${DEST}/libonnxruntime.so" || fail "cannot create ${DEST}/libonnxruntime.so"
}

if [ -f "${DEST}/${LIB_NAME}" ] && [ "$(sha256_of "${DEST}/${LIB_NAME}")" = "${LIB_SHA256}" ]; then
    link_lib
    echo "setup-ort: ${DEST}/${LIB_NAME} already present with the pinned sha256; nothing to do"
    exit 0
fi

command -v python3 >/dev/null 2>&1 || fail "python3 is needed to download the onnxruntime wheel"
python3 -m pip --version >/dev/null 2>&1 || fail "python3 -m pip is not available (install python3-pip)"

TMP="$(mktemp -d)"
trap 'rm -rf "${TMP}"' EXIT

echo "setup-ort: downloading onnxruntime ${ORT_VERSION} wheel from PyPI"
python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 "onnxruntime==${ORT_VERSION}" -d "${TMP}" >"${TMP}/pip.log" 2>&1 ||
    fail "pip download of onnxruntime==${ORT_VERSION} failed (no network or no PyPI access?); see: $(tail -n 1 "${TMP}/pip.log")"

WHEEL="$(ls "${TMP}"/onnxruntime-"${ORT_VERSION}"-*.whl 2>/dev/null | head -n 1 || true)"
[ -n "${WHEEL}" ] || fail "pip reported success but no onnxruntime-${ORT_VERSION} wheel is in ${TMP}"

# A wheel is a zip; Python's zipfile avoids depending on unzip being installed.
python3 - "${WHEEL}" "onnxruntime/capi/${LIB_NAME}" "${TMP}/${LIB_NAME}" <<'EOF' ||
import shutil, sys, zipfile
wheel, member, out = sys.argv[1:4]
with zipfile.ZipFile(wheel) as z, z.open(member) as src, open(out, "wb") as dst:
    shutil.copyfileobj(src, dst)
EOF
    fail "cannot extract onnxruntime/capi/${LIB_NAME} from $(basename "${WHEEL}")"

GOT="$(sha256_of "${TMP}/${LIB_NAME}")"
[ "${GOT}" = "${LIB_SHA256}" ] ||
    fail "sha256 of the downloaded ${LIB_NAME} is ${GOT}, expected ${LIB_SHA256}; refusing to install it"

mkdir -p "${DEST}" || fail "cannot create ${DEST}"
# Copy to a temporary name and rename, so an interrupted run never leaves a truncated library under
# the final name (the hash check above would catch it, but the runner would not).
cp "${TMP}/${LIB_NAME}" "${DEST}/.${LIB_NAME}.tmp" || fail "cannot write into ${DEST}"
mv -f "${DEST}/.${LIB_NAME}.tmp" "${DEST}/${LIB_NAME}" || fail "cannot move the library into ${DEST}"
link_lib
echo "setup-ort: installed ${DEST}/${LIB_NAME} (sha256 ok) and ${DEST}/libonnxruntime.so"
