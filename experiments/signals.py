"""Ctrl-C (SIGINT) and SIGTERM during a command, turned into exceptions that unwind the run.

:data:`INTERRUPTS` raises ``KeyboardInterrupt`` for SIGINT and :class:`Terminated` for SIGTERM,
so a run releases its lock, leaves its files whole and ends with the CLI's one-line report of
what was saved (``experiments.cli``). Nothing is installed on import: the CLI calls
:meth:`Interrupts.install` when it runs.

Imports: the standard library only (the handlers are installed before anything heavy imports).
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import sys
import threading

__all__ = ["Terminated", "Interrupts", "INTERRUPTS"]


class Terminated(BaseException):
    """SIGTERM, turned into an exception so the run releases its lock and says what it saved."""


class Interrupts:
    """Ctrl-C (SIGINT) and SIGTERM during a run: raised as exceptions (KeyboardInterrupt,
    :class:`Terminated`) that unwind the run (lock released, files whole) to a one-line report.

    Python can lose such an exception: raised inside a garbage-collector callback (JAX has one,
    run often while modules import) it is printed and ignored, and some imports swallow it. So
    the signal is also remembered: a lost one is delivered again from a helper thread; while
    heavy modules import it is only remembered (:meth:`deferred`) and raised afterwards. A
    signal ignored by the parent process (``nohup``, ``&`` without job control) stays ignored.
    """

    def __init__(self):
        self.pending: int | None = None
        self.saved = None
        self.deferring = False

    @staticmethod
    def _exc(signum: int) -> BaseException:
        return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    def _on_signal(self, signum, frame):
        self.pending = signum
        if not self.deferring:
            raise self._exc(signum)

    @contextlib.contextmanager
    def deferred(self):
        """Only remember a signal while heavy modules import (an exception raised inside a C
        extension's initialisation can abort the process), then raise it."""
        self.deferring = True
        try:
            yield
        finally:
            self.deferring = False
        self.check()

    def _unraisable(self, previous):
        def hook(hook_args) -> None:
            if hook_args.exc_type is not None and issubclass(hook_args.exc_type, (KeyboardInterrupt, Terminated)):
                signum = self.pending if self.pending is not None else signal.SIGINT
                threading.Timer(0.01, _thread.interrupt_main, (signum,)).start()
                return
            previous(hook_args)

        return hook

    def install(self) -> bool:
        """Install the handlers (main thread only; once); True if this call installed them."""
        if self.saved is not None or threading.current_thread() is not threading.main_thread():
            return False
        self.saved = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM), sys.unraisablehook)
        if self.saved[0] is signal.default_int_handler:
            signal.signal(signal.SIGINT, self._on_signal)
        if self.saved[1] in (signal.SIG_DFL, None):
            signal.signal(signal.SIGTERM, self._on_signal)
        sys.unraisablehook = self._unraisable(sys.unraisablehook)
        return True

    def restore(self) -> None:
        """Put back the handlers :meth:`install` replaced."""
        if self.saved is None:
            return
        old_int, old_term, old_hook = self.saved
        sys.unraisablehook = old_hook
        signal.signal(signal.SIGINT, old_int if old_int is not None else signal.default_int_handler)
        signal.signal(signal.SIGTERM, old_term if old_term is not None else signal.SIG_DFL)
        self.saved, self.pending = None, None

    def check(self) -> None:
        """Raise a signal that arrived but was lost on the way."""
        if self.pending is not None:
            raise self._exc(self.pending)


INTERRUPTS = Interrupts()
"""The process's one set of handlers (the CLI's)."""
