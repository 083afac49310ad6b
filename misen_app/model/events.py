"""A minimal, Qt-free observer: models emit events, views subscribe (napari's pattern, without Qt).

Callbacks run synchronously on the emitting thread; the GUI only mutates models on the GUI thread
(workers hand results back through Qt signals), so views may touch widgets inside callbacks.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

log = logging.getLogger(__name__)


class Event:
    """A named event with ``connect``/``disconnect``/``emit``. A failing callback is logged, never
    allowed to break the emitter or the other subscribers."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._callbacks: list[Callable[..., Any]] = []
        self._blocked = 0

    def connect(self, callback: Callable[..., Any]) -> Callable[..., Any]:
        if callback not in self._callbacks:
            self._callbacks.append(callback)
        return callback

    def disconnect(self, callback: Callable[..., Any]) -> None:
        if callback in self._callbacks:
            self._callbacks.remove(callback)

    def emit(self, *args: Any, **kwargs: Any) -> None:
        if self._blocked:
            return
        for cb in list(self._callbacks):
            try:
                cb(*args, **kwargs)
            except Exception:  # noqa: BLE001 - one bad view must not break the model
                log.exception("callback for event %r failed", self.name)

    def blocked(self):
        """Context manager: suppress emission inside the block."""
        event = self

        class _Block:
            def __enter__(self_inner):
                event._blocked += 1

            def __exit__(self_inner, *exc):
                event._blocked -= 1
                return False

        return _Block()
