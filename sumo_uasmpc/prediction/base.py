"""The Predictor protocol: observations in, one GMMPrediction per observed agent out."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from sumo_uasmpc.types import GMMPrediction, Horizon, Observation


@runtime_checkable
class Predictor(Protocol):
    """Forecasts every agent of an observation over a horizon.

    ``predict(obs, horizon)`` returns a tuple with one ``GMMPrediction`` per ``obs.agents``
    (same order, ``agent_id`` matching), each with ``horizon.steps`` steps ``horizon.dt`` apart,
    in the world frame.

    Optional: a class attribute ``uses_class_probs`` (read with ``getattr``, default True).
    False says the forecasts never read ``AgentState.class_probs``, and the closed loop then
    skips the simulated detector (``sim.perception``) for this predictor: its agents carry
    SUMO's one-hot true class, and nothing else changes (each agent's detector noise is its own
    seeded stream).
    """

    name: str

    def predict(self, obs: Observation, horizon: Horizon) -> tuple[GMMPrediction, ...]: ...
