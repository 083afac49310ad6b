"""The Qt layer: main window, views (pyvistaqt), panels, workers, error display."""
