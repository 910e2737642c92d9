"""One status vocabulary for every solver, and interrupts that are never solver failures.

``Plan.status`` is one of ``sumo_uasmpc.types.PLAN_STATUSES``:

* ``solved``: the solver converged (IPOPT ``Solve_Succeeded`` / ``Solved_To_Acceptable_Level``,
  FATROP ``Success`` / ``StopAtAcceptablePoint``) and the plan violates no keep-out row;
* ``violation``: the solver converged but the best plan it found violates a keep-out row by
  more than ``violation_tol`` (the least-violation plan of an infeasible step);
* ``max_iter``: the iteration limit was hit; ``time_limit``: IPOPT's CPU-time limit was hit;
* ``stalled``: the solver stopped because its steps became too small to make progress (FATROP
  ``StopAtTinyStep``, IPOPT ``Search_Direction_Becomes_Too_Small``): like a limit, an
  unconverged stop whose last iterate may still be a safe plan (``UASMPCConfig.at_limit``);
* ``infeasible``: the solver reported (local) infeasibility (only with hard keep-out rows);
* ``numerical_error``: anything else (restoration failure, invalid numbers,
  evaluation errors).

The raw solver message goes to ``Plan.solver_message``. A signal that arrives during a solve
(Ctrl-C, or any signal whose Python handler raises) is not a status: IPOPT swallows the
``KeyboardInterrupt`` CasADi raises in it and reports ``NonIpopt_Exception_Thrown``, and FATROP
drops it and carries on (its iterations derailed). ``SignalGuard`` sees the handler's exception
and ``plan()`` re-raises it after the solve (a ``KeyboardInterrupt`` as ``SolveInterrupted``):
IPOPT is stopped at once, FATROP is left to finish its (short) solve undisturbed.
"""

from __future__ import annotations

import signal
import threading
from typing import Optional

__all__ = ["SolveInterrupted", "SignalGuard", "ipopt_status", "fatrop_status", "FATROP_FLAGS"]

#: IPOPT ``return_status`` -> status (anything not listed is a numerical error)
_IPOPT = {
    "Solve_Succeeded": "solved",
    "Solved_To_Acceptable_Level": "solved",
    "Maximum_Iterations_Exceeded": "max_iter",
    "Maximum_CpuTime_Exceeded": "time_limit",
    "Maximum_WallTime_Exceeded": "time_limit",
    "Infeasible_Problem_Detected": "infeasible",
    "Search_Direction_Becomes_Too_Small": "stalled",
}

#: FATROP's ``IpSolverReturnFlag`` (CasADi stats ``fatrop.return_flag``), in enum order
FATROP_FLAGS = (
    "Success", "MaxIterExceeded", "StopAtTinyStep", "StopAtAcceptablePoint", "LocalInfeasibility",
    "FeasiblePointFound", "DivergingIterates", "ErrorInStepComputation", "InvalidOption",
    "InternalError", "Unknown",
)
_FATROP = {"Success": "solved", "StopAtAcceptablePoint": "solved", "MaxIterExceeded": "max_iter",
           "StopAtTinyStep": "stalled", "LocalInfeasibility": "infeasible"}


class SolveInterrupted(KeyboardInterrupt):
    """A solve was interrupted by a signal (Ctrl-C): raised out of ``UASMPC.plan`` so that the
    step is never recorded as a solver failure. A ``KeyboardInterrupt``, so callers that
    handle Ctrl-C handle it."""


def ipopt_status(return_status: str) -> str:
    """The status of an IPOPT ``return_status``."""
    return _IPOPT.get(return_status, "numerical_error")


def fatrop_status(return_flag: int) -> tuple[str, str]:
    """(status, flag name) of a FATROP return flag; -1 is an exception inside FATROP."""
    name = FATROP_FLAGS[return_flag] if 0 <= return_flag < len(FATROP_FLAGS) else f"exception ({return_flag})"
    return _FATROP.get(name, "numerical_error"), name


class SignalGuard:
    """Context manager around a solve that remembers what the Python handlers of SIGINT and
    SIGTERM raised while it ran. The handlers still run; with ``stop=True`` their exception also
    reaches the solver (IPOPT then stops at once), with ``stop=False`` it is held back until the
    solve ends (FATROP does not stop on it: an exception inside its evaluations only derails the
    iterations, so it is better left to finish). ``raised`` is that exception or None;
    ``reraise()`` raises it (a ``KeyboardInterrupt`` as ``SolveInterrupted``). Outside the main
    thread it does nothing: Python runs signal handlers in the main thread only, so no solve
    there is interrupted."""

    _SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None)) if s)

    def __init__(self, stop: bool = True) -> None:
        self.raised: Optional[BaseException] = None
        self.stop = stop
        self._saved: dict = {}

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is not threading.main_thread():
            return self
        for sig in self._SIGNALS:
            handler = signal.getsignal(sig)
            if callable(handler):
                self._saved[sig] = handler
                signal.signal(sig, self._wrap(handler))
        return self

    def _wrap(self, handler):
        def wrapped(signum, frame):
            try:
                handler(signum, frame)
            except BaseException as exc:
                if self.raised is None:
                    self.raised = exc
                if self.stop:
                    raise

        return wrapped

    def __exit__(self, *exc) -> bool:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved = {}
        return False

    def reraise(self) -> None:
        """Raise what a handler raised during the solve, if anything."""
        if self.raised is None:
            return
        if isinstance(self.raised, KeyboardInterrupt) and not isinstance(self.raised, SolveInterrupted):
            raise SolveInterrupted("UA-SMPC solve interrupted by a signal") from self.raised
        raise self.raised
