"""The Planner protocol: one frozen PlannerInput in, one Plan out."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from sumo_uasmpc.types import Plan, PlannerInput


@runtime_checkable
class Planner(Protocol):
    """Plans the ego's motion for one step. Must never raise on a failed solve: it returns a
    fallback ``Plan`` instead (see ``Plan.fallback``). An interrupt (Ctrl-C) during a solve is
    not a failure: it propagates as a ``KeyboardInterrupt``."""

    def plan(self, inp: PlannerInput) -> Plan: ...

    def reset(self) -> None:
        """Forget warm-start state (call at the start of an episode)."""
        ...
