"""SIGINT and SIGTERM for the long commands (``umiable collect``, ``umiable train``): they stop
at a point where their work is saved, and say how to resume.

:class:`Interrupted` is what such a command raises (a ``KeyboardInterrupt``, so code that does
not know it still stops); its ``exit_code`` is the shell's for death by that signal.
:class:`SignalHandlers` installs a handler for both signals while a ``with`` block runs (in the
main thread only: elsewhere Python cannot take signals) and puts the old ones back after it;
subclasses say what a signal does.
"""
from __future__ import annotations

import signal
import threading
from typing import Any

__all__ = ["Interrupted", "SignalHandlers"]


class Interrupted(KeyboardInterrupt):
    """A command stopped by SIGINT or SIGTERM, its work saved; the message is ``what + detail``
    with ``what`` "interrupted" (SIGINT) or "terminated" (SIGTERM)."""

    def __init__(self, signum: int, detail: str) -> None:
        self.signum = int(signum)
        what = "interrupted" if self.signum == signal.SIGINT else "terminated"
        super().__init__(what + detail)

    @property
    def exit_code(self) -> int:
        """The shell's code for death by this signal: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + self.signum


class SignalHandlers:
    """While the ``with`` block runs, SIGINT and SIGTERM call :meth:`handle`."""

    def __init__(self) -> None:
        self._old: dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._dispatch)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()

    def _dispatch(self, signum, frame) -> None:
        self.handle(signum)

    def handle(self, signum: int) -> None:
        raise NotImplementedError
