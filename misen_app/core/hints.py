"""Refusals worded for two audiences: what to do next is a button in the GUI and a command in the CLI.

An exception mixing in :class:`Hinted` carries ``message`` (the refusal itself, in words both share),
``gui_hint`` (what to press: "'Robot: done', or Abort") and ``cli_hint`` (what to type: "`misen gate
finish`"). ``str(exc)`` is the CLI's text (message + cli_hint), as before, so command output and JSON keep
their words; the GUI shows :func:`gui_text` (message + gui_hint) -- before, the pane and the planning
panel showed "`misen gate finish`" or "--allow-unvalidated" to a user who has no command line.
"""

from __future__ import annotations


def _join(message: str, hint: str) -> str:
    return f"{message} ({hint})" if hint else message


class Hinted:
    """Mixin for exceptions (and returned refusals) with a message and per-audience hints."""

    message: str = ""
    gui_hint: str = ""
    cli_hint: str = ""

    def _hint(self, message: str, gui_hint: str = "", cli_hint: str = "") -> str:
        """Set the three parts; returns the CLI's text (what ``str()`` gives)."""
        self.message, self.gui_hint, self.cli_hint = str(message), str(gui_hint), str(cli_hint)
        return _join(self.message, self.cli_hint)

    @property
    def gui_text(self) -> str:
        return _join(self.message, self.gui_hint)


class Refusal(Hinted, str):
    """A refusal that is returned, not raised (e.g. ``GatingMachine.case_refusal``): a ``str`` (the CLI's
    text, so callers that print or search it keep working) that also has :attr:`gui_text`."""

    def __new__(cls, message: str, gui_hint: str = "", cli_hint: str = "") -> "Refusal":
        obj = str.__new__(cls, _join(str(message), str(cli_hint)))
        obj._hint(message, gui_hint, cli_hint)
        return obj


def gui_text(exc) -> str:
    """The GUI's words for a refusal: :attr:`Hinted.gui_text` when it has them, else ``str(exc)``."""
    return exc.gui_text if isinstance(exc, Hinted) else str(exc)
