#!/usr/bin/env bash
# Install what is missing, then run the whole test suite (GUI tests on a virtual display).
# Extra arguments go to pytest, e.g. tests/unit -k registration.
set -euo pipefail
cd "$(dirname "$0")/.."
bash packaging/setup_env.sh
export MISEN_DATA_DIR="${MISEN_DATA_DIR:-$(mktemp -d)}"
export QT_QPA_PLATFORM=xcb
exec xvfb-run -a -s "-screen 0 1680x1050x24" .venv/bin/python -m pytest "$@"
