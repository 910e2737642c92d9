"""SIGINT and SIGTERM: stop the work promptly, and never let a signal change a result.

IPOPT runs Python's signal check inside its iterations; a ``KeyboardInterrupt`` raised there is
caught by IPOPT and reported as the solver status ``NonIpopt_Exception_Thrown``, which the
planner would record as a solver failure and a fallback step, and the episode would go on. The
handler installed by :func:`handled` therefore never raises inside a CasADi function call: it
records the signal (:func:`pending`) and returns, the solve finishes as if nothing happened, and
the loop raises at its next check (:func:`raise_pending`, called after every simulation step and
before a result is committed). Inside :func:`deferred` (a folder being moved into place) it
is held the same way. Everywhere else it raises :class:`Interrupted` at once. Either way
the signal is recorded first, so even an interrupt that some C extension swallowed is seen by
the next check.

Only the standard library is imported: worker processes import this module before anything else.
"""

from __future__ import annotations

import contextlib
import os
import signal
from types import FrameType
from typing import Iterator, Optional

__all__ = ["HANDLED", "Interrupted", "block_interrupts", "deferred", "exit_status", "handled",
           "ignore_interrupts", "pending", "raise_pending"]

#: The signals that stop the work (Ctrl-C, and what ``kill``, systemd or a batch scheduler send).
HANDLED: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
#: CasADi's Python wrapper; a signal arriving while it runs a Function is deferred.
_CASADI_CALLS = frozenset({"call", "__call__"})

_pending: Optional[int] = None
_deferring = 0  # depth of :func:`deferred` blocks


class Interrupted(KeyboardInterrupt):
    """The work was stopped by ``signum`` (a ``KeyboardInterrupt``, so that ``except Exception``
    clauses, e.g. a sweep worker's, never mistake it for a failed run)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"interrupted by {signal.Signals(self.signum).name}")


def exit_status(signum: int) -> int:
    """The shell's status for a process stopped by ``signum``: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


def pending() -> Optional[int]:
    """The first signal received since :func:`handled` was entered (None: none)."""
    return _pending


def raise_pending() -> None:
    """Raise :class:`Interrupted` if a signal was received (a deferred or a swallowed one)."""
    if _pending is not None:
        raise Interrupted(_pending)


def _in_casadi_call(frame: Optional[FrameType]) -> bool:
    """Whether the interrupted Python frame is CasADi's wrapper running a Function (a solve):
    the handler runs in the frame whose C call checked for signals."""
    if frame is None:
        return False
    code = frame.f_code
    return code.co_name in _CASADI_CALLS and os.path.basename(os.path.dirname(code.co_filename)) == "casadi"


def _handler(signum: int, frame: Optional[FrameType]) -> None:
    global _pending
    if _pending is None:
        _pending = signum
    if not (_deferring or _in_casadi_call(frame)):
        raise Interrupted(signum)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold a signal inside the block (recorded, raised at the next check after it): for steps
    that must not be split, such as moving an old folder aside and the new one into its place."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Install the handler for SIGINT and SIGTERM (main thread only), restore the previous
    handlers on exit. The pending signal is cleared on entry and on exit."""
    global _pending
    _pending = None
    previous = {s: signal.signal(s, _handler) for s in HANDLED}
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
        _pending = None


def ignore_interrupts() -> None:
    """SIGINT is for the parent (a sweep): a worker ignores it and is stopped by its parent, so
    a Ctrl-C in the terminal, which reaches the whole process group, never ends a run half-way
    with a traceback or a swallowed interrupt."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextlib.contextmanager
def block_interrupts() -> Iterator[None]:
    """Block SIGINT while starting a worker process: the child inherits the blocked mask, so a
    Ctrl-C during its start-up (before it can call :func:`ignore_interrupts`) is not delivered
    to it. A SIGINT that arrives meanwhile is delivered to this process on exit."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - Windows
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
