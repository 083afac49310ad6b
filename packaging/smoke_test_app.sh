#!/usr/bin/env bash
# Smoke test of the desktop build (after `bash packaging/build_app.sh`): start dist/misen-planner on a
# virtual display with --screenshot, then check the picture: the right size, not blank, and the demo
# case in it (the head CT in the three slice views). Usage: bash packaging/smoke_test_app.sh [SHOT.png]
set -euo pipefail
cd "$(dirname "$0")/.."
APP=${MISEN_APP:-dist/misen-planner/misen-planner}
SHOT=${1:-build/smoke/screenshot.png}
VENV=${MISEN_VENV:-.venv}
[ -x "$APP" ] || { echo "smoke: $APP not found; run bash packaging/build_app.sh first" >&2; exit 1; }
mkdir -p "$(dirname "$SHOT")"
rm -f "$SHOT"
DATA=$(mktemp -d)
trap 'rm -rf "$DATA"' EXIT
echo "smoke: $("$APP" --version)"
start=$(date +%s)
# a clean environment: nothing from the build's virtual environment or source tree may leak in
env -i HOME="$DATA" PATH=/usr/bin:/bin MISEN_DATA_DIR="$DATA" QT_QPA_PLATFORM=xcb \
  xvfb-run -a -s "-screen 0 1680x1050x24" "$APP" --screenshot "$SHOT" --json > "$DATA/summary.json"
echo "smoke: the app ran and exited in $(( $(date +%s) - start )) s: $(cat "$DATA/summary.json" | tr -d '\n ')"
"$VENV/bin/python" packaging/desktop/check_screenshot.py "$SHOT" "$DATA/summary.json"
