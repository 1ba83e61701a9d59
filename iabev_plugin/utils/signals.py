"""SIGINT and SIGTERM as an exception, so that a command stops cleanly.

Python turns SIGINT into ``KeyboardInterrupt``, but SIGTERM (what ``kill``,
``timeout`` and job schedulers send) ends the process at once: no
``finally`` runs and temporary output stays behind.  Inside
:func:`signals_as_interrupt` both raise :class:`Interrupted` (a
``KeyboardInterrupt``) in the main thread, so every ``try/finally`` and
``except BaseException`` cleanup of the package (atomic writes, the
synthetic world's temporary folder) runs; the CLI then prints one line.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator, Sequence

HANDLED_SIGNALS = (signal.SIGINT, signal.SIGTERM)

# The signals :func:`signals_as_interrupt` turned into :class:`Interrupted`
# (in order): a library that catches the exception and raises another one
# (mmengine's ``Config.pretty_text`` turns anything raised while yapf
# formats the config into a ``SyntaxError`` holding the whole config) does
# not hide that the command was stopped.
RECEIVED: list = []
# Depth of :func:`deferred_signals` blocks, and the signal that arrived in
# one (raised when the outermost ends).
_DEFERRING = [0]
_PENDING: list = []


class Interrupted(KeyboardInterrupt):
    """A command was stopped by a signal (``signum``)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = int(signum)

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """The shell's convention for death by a signal: 128 + its number."""
        return 128 + self.signum


@contextlib.contextmanager
def signals_as_interrupt(signums: Sequence[int] = HANDLED_SIGNALS
                         ) -> Iterator[None]:
    """Raise :class:`Interrupted` on the first of ``signums``; a second
    signal while the cleanup runs is ignored (the cleanup is short).

    Outside the main thread (signal handlers can only be set there) this
    does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in signums}

    def handler(signum, frame):
        for s in signums:
            signal.signal(s, signal.SIG_IGN)
        RECEIVED.append(int(signum))
        if _DEFERRING[0]:
            _PENDING.append(int(signum))
            return
        raise Interrupted(signum)

    RECEIVED.clear()
    _PENDING.clear()
    for s in signums:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def interruption_of(err: BaseException):
    """The :class:`Interrupted` / ``KeyboardInterrupt`` behind ``err``: err
    itself, one in its ``__cause__`` / ``__context__`` chain, or else the
    signal the handler received while the command ran; None if none."""
    seen = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return err
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    if RECEIVED:
        return Interrupted(RECEIVED[0])
    return None


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Hold the interrupt back while a few renames that belong together run
    (move the old output aside, the new one into place): an interrupt
    between them would leave neither.  A signal that arrives meanwhile is
    recorded by the handler of :func:`signals_as_interrupt` and raised as
    :class:`Interrupted` when the block ends.  (Done in Python, not with
    ``pthread_sigmask``: that blocks a signal for one thread only, and the
    kernel hands it to another - torch's, a progress bar's.)"""
    _DEFERRING[0] += 1
    try:
        yield
    finally:
        _DEFERRING[0] -= 1
    if not _DEFERRING[0] and _PENDING:
        raise Interrupted(_PENDING.pop(0))
