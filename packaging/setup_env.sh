#!/usr/bin/env bash
# Set up what MISEN Planner needs on a fresh Debian machine; safe to run again (does only what is missing).
#  - as root: the Debian packages a Qt/VTK app needs on a headless machine (virtual display, xcb, GL),
#    and the DICOM peers the networking tests start on loopback (Orthanc as PACS, dcmtk as scanner);
#  - a virtual environment in .venv with the app and its test tools (pip install -e ".[test]").
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES=(
  xvfb xauth
  libxcb-icccm4 libxcb-image0 libxcb-keysyms1 libxcb-randr0 libxcb-render-util0 libxcb-shape0
  libxcb-xinerama0 libxcb-xkb1 libxkbcommon-x11-0 libxcb-cursor0 libxkbcommon0
  libgl1 libegl1 libgl1-mesa-dri libglu1-mesa libxrender1 libxext6 libsm6 libice6 libxt6
  libfontconfig1 libdbus-1-3 fonts-dejavu-core
  python3-venv
  orthanc dcmtk
)

if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  missing=()
  for p in "${DEB_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >/dev/null
    apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null
  fi
elif [ "$(id -u)" != "0" ]; then
  echo "setup: not root; assuming the Debian packages for Qt/Xvfb are installed (see packaging/setup_env.sh)"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.misen-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Python packages into .venv (first time takes a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  .venv/bin/python -m pip install -q --no-deps -e plugins/misen_geometric_landmarks   # the example plugin
  echo "$want" > "$stamp"
fi
