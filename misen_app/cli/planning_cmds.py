"""CLI commands of the planning area (filled in by its issue)."""

from __future__ import annotations


def register(sub, bench) -> None:
    """Add this area's commands to the ``misen`` sub-parsers and its benchmarks to ``misen bench``."""
