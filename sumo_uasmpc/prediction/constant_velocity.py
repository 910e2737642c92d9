"""The constant-velocity baseline predictor (paper, section IV).

Each agent keeps its current velocity: one mode (weight 1) whose means are
``position + velocity * k * dt`` for k = 1..N, with the same isotropic covariance
``sigma2 * I`` at every step. The paper uses sigma2 = 0.02 m^2 (chosen by a small sweep), so
the predictive entropy is constant: ln(2 pi e sigma2) ~= -1.0742 nats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sumo_uasmpc.types import EgoState, GMMPrediction, Horizon, Observation

#: The paper's fixed covariance scale [m^2].
PAPER_SIGMA2 = 0.02


def gaussian_entropy_2d(cov: np.ndarray) -> np.ndarray:
    """Differential entropy [nats] of 2-D Gaussians with covariances ``cov`` (..., 2, 2) [m^2]:
    0.5 ln((2 pi e)^2 det cov) -> (...)."""
    return 0.5 * np.log((2.0 * math.pi * math.e) ** 2 * np.linalg.det(cov))


@dataclass(frozen=True)
class ConstantVelocityPredictor:
    """Constant-velocity forecasts with a fixed covariance (implements ``Predictor``).

    sigma2 [m^2] > 0: the variance of each position coordinate at every step (covariance
    ``sigma2 * I``, independent of the horizon, as in the paper).
    """

    sigma2: float = PAPER_SIGMA2
    name: str = field(default="constant_velocity", init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma2) and self.sigma2 > 0):
            raise ValueError(f"ConstantVelocityPredictor.sigma2 must be > 0, got {self.sigma2}")

    @property
    def entropy(self) -> float:
        """The (constant) differential entropy of every step's forecast [nats]: ln(2 pi e sigma2)."""
        return math.log(2.0 * math.pi * math.e * self.sigma2)

    def _forecast(self, positions: np.ndarray, velocities: np.ndarray, horizon: Horizon) -> tuple[np.ndarray, np.ndarray]:
        """Means (A, N, 2) [m] and the shared covariance block (1, N, 2, 2) [m^2] for agents with
        positions (A, 2) [m] and velocities (A, 2) [m/s]."""
        t = horizon.dt * np.arange(1, horizon.steps + 1)  # (N,) [s]
        means = positions[:, None, :] + velocities[:, None, :] * t[None, :, None]
        covs = np.broadcast_to(self.sigma2 * np.eye(2), (1, horizon.steps, 2, 2))
        return means, covs

    def predict(self, obs: Observation, horizon: Horizon) -> tuple[GMMPrediction, ...]:
        """One single-mode ``GMMPrediction`` per ``obs.agents`` (same order): weights (1,),
        means (1, N, 2) [m] at times dt..N dt, covs (1, N, 2, 2) = sigma2 * I [m^2]."""
        if not obs.agents:
            return ()
        pos = np.stack([a.position for a in obs.agents])
        vel = np.stack([a.velocity for a in obs.agents])
        means, covs = self._forecast(pos, vel, horizon)
        w = np.ones(1)
        return tuple(
            GMMPrediction(a.agent_id, w, means[i : i + 1], covs, horizon.dt)
            for i, a in enumerate(obs.agents)
        )

    def predict_ego(self, ego: EgoState, horizon: Horizon, agent_id: str = "ego") -> GMMPrediction:
        """The same forecast for the ego (the paper's f^EV of the baseline), world frame."""
        means, covs = self._forecast(ego.position[None], ego.velocity[None], horizon)
        return GMMPrediction(agent_id, np.ones(1), means, covs, horizon.dt)
