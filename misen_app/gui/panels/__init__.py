"""Dockable panels. Each module in :data:`PANEL_MODULES` exposes ``create_panel(window) -> QWidget`` (with a
``panel_title`` attribute); the main window imports them lazily and docks them in the right dock area.
A missing or failing panel is logged and shown in the status bar, never fatal."""

PANEL_MODULES = [
    "misen_app.gui.panels.landmarks_panel",
    "misen_app.gui.panels.registration_panel",
    "misen_app.gui.panels.tre_overlay_panel",
    "misen_app.gui.panels.planning_panel",
    "misen_app.gui.panels.camera_panel",
    "misen_app.gui.panels.inspection_panel",
]
