#!/usr/bin/env bash
# Creates the virtual environment with everything the project needs, on a fresh Debian machine too.
# Usage: scripts/setup_env.sh [VENV_DIR] [PYTHON]
set -euo pipefail
venv=${1:-.venv}
python=${2:-python3}
torch_version=${TORCH_VERSION:-2.13.0}

# open3d's Python module links against libusb-1.0 and fails to import without it.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing the Debian package libusb-1.0-0 (open3d needs it)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: open3d needs the system library libusb-1.0; install it first (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi

[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
pip=("$venv/bin/python" -m pip install --quiet --disable-pip-version-check)
# Pinned first so that the package's open 'torch' requirement is already met (no multi-GB CUDA download).
"${pip[@]}" "torch==${torch_version}"
"${pip[@]}" -e ".[test]"
"$venv/bin/python" -c "import open3d, torch, gtrefine, cdmodels" \
  || { echo "setup: the environment in $venv does not import; see the errors above" >&2; exit 1; }
echo "setup: environment ready in $venv"
