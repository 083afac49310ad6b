#!/usr/bin/env bash
# Install what is missing, then start MISEN Planner (no argument: the built-in demo case).
# Extra arguments go to `misen gui`, e.g. a DICOM folder, or --screenshot shot.png.
# Without a display (a headless machine) the app runs on a virtual display (Xvfb).
set -euo pipefail
cd "$(dirname "$0")/.."
bash packaging/setup_env.sh
if [ -n "${DISPLAY:-}" ] || [ -n "${WAYLAND_DISPLAY:-}" ]; then
  exec .venv/bin/misen gui "$@"
else
  echo "run_app: no display found; running on a virtual display (xvfb-run)"
  exec xvfb-run -a -s "-screen 0 1680x1050x24" .venv/bin/misen gui "$@"
fi
