#!/usr/bin/env bash
# Put MISEN Planner into the desktop menu of the current user (no root): a link to the executable in
# ~/.local/bin, the desktop entry and the icon under ~/.local/share. Run from the unpacked build folder.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p ~/.local/bin ~/.local/share/applications ~/.local/share/icons/hicolor/256x256/apps \
  ~/.local/share/icons/hicolor/scalable/apps
ln -sf "$HERE/misen-planner" ~/.local/bin/misen-planner
sed "s|^Exec=misen-planner|Exec=$HERE/misen-planner|; s|^TryExec=misen-planner|TryExec=$HERE/misen-planner|" \
  "$HERE/share/applications/misen-planner.desktop" > ~/.local/share/applications/misen-planner.desktop
cp "$HERE/share/icons/hicolor/256x256/apps/misen-planner.png" ~/.local/share/icons/hicolor/256x256/apps/
cp "$HERE/share/icons/hicolor/scalable/apps/misen-planner.svg" ~/.local/share/icons/hicolor/scalable/apps/
command -v update-desktop-database >/dev/null && update-desktop-database ~/.local/share/applications || true
echo "installed: ~/.local/share/applications/misen-planner.desktop -> $HERE/misen-planner"
