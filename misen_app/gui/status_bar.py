"""The status bar's messages: elided to the room they have, the full text in the tooltip and in a log.

Qt's own temporary message is painted in whatever room the permanent widgets (the cursor read-out, the job
progress) leave, and cut there: a long refusal ran into the cursor read-out and its end -- often the part
that says what to do -- was lost. :class:`MessageStatusBar` shows messages in a label that takes the free
room, ends with "…" when the text is longer (the whole text in its tooltip), and keeps the last
:data:`LOG_SIZE` messages with their time (View > Messages…, or a click on the message, shows them).
``showMessage``/``clearMessage``/``currentMessage`` keep Qt's signatures (a timeout in ms clears the
message, the log keeps it), so callers need no change.
"""

from __future__ import annotations

import collections
import time

from PySide6 import QtCore, QtGui, QtWidgets

#: messages kept for the log
LOG_SIZE = 200


class _MessageLabel(QtWidgets.QLabel):
    clicked = QtCore.Signal()

    def __init__(self) -> None:
        super().__init__("")
        self.full_text = ""
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Preferred)
        self.setMinimumWidth(40)

    def set_full_text(self, text: str) -> None:
        self.full_text = text
        self.setToolTip(text if text else "")
        self._elide()

    def _elide(self) -> None:
        text = " ".join(self.full_text.split())   # one line
        self.setText(self.fontMetrics().elidedText(text, QtCore.Qt.TextElideMode.ElideRight, max(0, self.width() - 4)))

    def is_elided(self) -> bool:
        return self.text() != " ".join(self.full_text.split())

    def resizeEvent(self, event) -> None:  # noqa: N802 (Qt)
        super().resizeEvent(event)
        self._elide()

    def mousePressEvent(self, event) -> None:  # noqa: N802 (Qt)
        self.clicked.emit()
        super().mousePressEvent(event)


class MessageStatusBar(QtWidgets.QStatusBar):
    """A status bar whose messages never run into the permanent widgets (see the module docstring)."""

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        # as QMainWindow.statusBar() makes its own: the bar's width never widens the window
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Fixed)
        self.message_label = _MessageLabel()
        self.message_label.setToolTip("")
        self.message_label.clicked.connect(self.show_log)
        self.addWidget(self.message_label, 1)
        self.log: collections.deque[tuple[str, str]] = collections.deque(maxlen=LOG_SIZE)  # (hh:mm:ss, text)
        self._clear_timer = QtCore.QTimer(self)
        self._clear_timer.setSingleShot(True)
        self._clear_timer.timeout.connect(self.clearMessage)
        self._log_dialog: QtWidgets.QDialog | None = None

    # Qt's API (Python callers get these; Qt's own status tips still use the C++ ones, briefly)
    def showMessage(self, text: str, timeout: int = 0) -> None:  # noqa: N802 (Qt)
        text = str(text)
        self.message_label.set_full_text(text)
        if text:
            self.log.append((time.strftime("%H:%M:%S"), text))
            if self._log_dialog is not None and self._log_dialog.isVisible():
                self._fill_log()
        if timeout and timeout > 0:
            self._clear_timer.start(int(timeout))
        else:
            self._clear_timer.stop()
        self.messageChanged.emit(text)

    def clearMessage(self) -> None:  # noqa: N802 (Qt)
        self._clear_timer.stop()
        self.message_label.set_full_text("")
        super().clearMessage()
        self.messageChanged.emit("")

    def currentMessage(self) -> str:  # noqa: N802 (Qt)
        return self.message_label.full_text or super().currentMessage()

    # the log
    def show_log(self) -> QtWidgets.QDialog:
        """The last messages, newest last, in a non-modal window (selectable text)."""
        if self._log_dialog is None:
            d = QtWidgets.QDialog(self.window())
            d.setWindowTitle("Messages")
            lay = QtWidgets.QVBoxLayout(d)
            self._log_view = QtWidgets.QPlainTextEdit()
            self._log_view.setReadOnly(True)
            lay.addWidget(self._log_view)
            d.resize(700, 360)
            self._log_dialog = d
        self._fill_log()
        self._log_dialog.show()
        self._log_dialog.raise_()
        return self._log_dialog

    def _fill_log(self) -> None:
        self._log_view.setPlainText("\n".join(f"{t}  {m}" for t, m in self.log))
        self._log_view.moveCursor(QtGui.QTextCursor.MoveOperation.End)
