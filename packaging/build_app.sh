#!/usr/bin/env bash
# Build the one-folder Linux desktop app with PyInstaller: dist/misen-planner/ (not part of the test suite).
#   bash packaging/build_app.sh            # set-up (packaging/setup_env.sh), then the build; prints size and time
#   bash packaging/smoke_test_app.sh       # start the built app with --screenshot and check the picture
# MISEN_VENV=/path/to/venv uses that environment instead of .venv (it must have the app installed).
# Reproducible: pinned PyInstaller, SOURCE_DATE_EPOCH from the last commit, PYTHONHASHSEED=0, clean work dir.
set -euo pipefail
cd "$(dirname "$0")/.."
PYINSTALLER_VERSION=6.22.3
VENV=${MISEN_VENV:-.venv}
if [ -z "${MISEN_VENV:-}" ]; then
  bash packaging/setup_env.sh
fi
PY="$VENV/bin/python"
if ! "$PY" -c "import PyInstaller, sys; sys.exit(PyInstaller.__version__ != '$PYINSTALLER_VERSION')" 2>/dev/null; then
  echo "build: installing PyInstaller $PYINSTALLER_VERSION into $VENV"
  "$PY" -m pip install -q "pyinstaller==$PYINSTALLER_VERSION"
fi
VERSION=$("$PY" -c "from importlib.metadata import version; print(version('misen-planner'))")
export SOURCE_DATE_EPOCH=$(git log -1 --format=%ct 2>/dev/null || date +%s)
export PYTHONHASHSEED=0
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
echo "build: MISEN Planner $VERSION with PyInstaller $PYINSTALLER_VERSION ($("$PY" --version))"
start=$(date +%s)
rm -rf build/pyinstaller dist/misen-planner
"$PY" -m PyInstaller --noconfirm --clean --log-level WARN \
  --workpath build/pyinstaller --distpath dist packaging/desktop/misen-planner.spec
APP=dist/misen-planner
# desktop integration: entry and icon (install-desktop.sh puts them into ~/.local/share)
mkdir -p "$APP/share/applications" "$APP/share/icons/hicolor/256x256/apps" "$APP/share/icons/hicolor/scalable/apps"
cp resources/icons/misen-planner.png "$APP/share/icons/hicolor/256x256/apps/misen-planner.png"
cp resources/icons/misen-planner.svg "$APP/share/icons/hicolor/scalable/apps/misen-planner.svg"
sed "s/@VERSION@/$VERSION/" packaging/desktop/misen-planner.desktop > "$APP/share/applications/misen-planner.desktop"
cp packaging/desktop/install-desktop.sh "$APP/install-desktop.sh"
cp CHANGELOG.md LICENSE "$APP/"
echo "$VERSION" > "$APP/VERSION"
end=$(date +%s)
size=$(du -sm "$APP" | cut -f1)
echo "build: $APP ($size MB, $(find "$APP" -type f | wc -l) files) in $((end - start)) s"
