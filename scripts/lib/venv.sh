# Sourced by the set-up scripts: make_venv DIR creates a Python virtual environment at DIR with
# $PYTHON (default python3), installing Debian's python3-venv first when venv/ensurepip is missing.
make_venv() {
    local venv="$1" py="${PYTHON:-python3}"
    if ! "$py" -c 'import venv, ensurepip' >/dev/null 2>&1; then
        echo "python3 venv/ensurepip missing; installing python3-venv with apt-get" >&2
        local sudo=""
        [ "$(id -u)" -ne 0 ] && sudo=sudo
        $sudo apt-get update
        $sudo apt-get install -y python3-venv
    fi
    [ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
}
