"""Application state without Qt (case, layers, plan, registration session), with change events."""
