"""The constant-velocity baseline predictor (paper, section IV).

Each agent keeps its current velocity: one mode (weight 1) whose means are
``position + velocity * k * dt`` for k = 1..N, with the same isotropic covariance
``sigma2 * I`` at every step. The paper uses sigma2 = 0.02 m^2 (chosen by a small sweep), so
the predictive entropy is constant: ln(2 pi e sigma2) ~= -1.0742 nats.

``calibration='fitted'`` multiplies step t's covariance by the factor fitted by
``sumo-uasmpc calibrate`` (``prediction.calibration``), read from
:data:`CALIBRATION_FILE` (one record per horizon, for sigma2 = 0.02), so that the baseline can be
calibrated like the learned predictors.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.types import EgoState, GMMPrediction, Horizon, Observation

#: The paper's fixed covariance scale [m^2].
PAPER_SIGMA2 = 0.02
#: The shipped fitted calibration of the baseline: {"short": record, "long": record}.
CALIBRATION_FILE: Path = Path(__file__).resolve().parent / "checkpoints" / "constant_velocity_calibration.json"


def gaussian_entropy_2d(cov: np.ndarray) -> np.ndarray:
    """Differential entropy [nats] of 2-D Gaussians with covariances ``cov`` (..., 2, 2) [m^2]:
    0.5 ln((2 pi e)^2 det cov) -> (...)."""
    return 0.5 * np.log((2.0 * math.pi * math.e) ** 2 * np.linalg.det(cov))


@dataclass(frozen=True)
class ConstantVelocityPredictor:
    """Constant-velocity forecasts with a fixed covariance (implements ``Predictor``).

    sigma2 [m^2] > 0: the variance of each position coordinate at every step (covariance
    ``sigma2 * I``, independent of the horizon, as in the paper). calibration: 'none' or
    'fitted' (per-step factors from ``calibration_file``, default :data:`CALIBRATION_FILE`;
    ValueError naming the file if it is missing, unreadable, fitted for another sigma2 or
    lacks ``horizon`` when one is given); chance_level: the planner's p, at which a level-map
    calibration's factors are derived (``Calibration.scales_at``).
    """

    sigma2: float = PAPER_SIGMA2
    calibration: str = "none"
    calibration_file: Optional[Path] = None
    horizon: Optional[Horizon] = None
    chance_level: float = 0.95
    name: str = field(default="constant_velocity", init=False)
    uses_class_probs = False  # (a class attribute, not a field) the loop skips the detector
    _scales: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma2) and self.sigma2 > 0):
            raise ValueError(f"ConstantVelocityPredictor.sigma2 must be > 0, got {self.sigma2}")
        if self.calibration not in ("none", "fitted"):
            raise ValueError(f"ConstantVelocityPredictor.calibration must be 'none' or 'fitted', got {self.calibration!r}")
        if not 0.0 < self.chance_level < 1.0:
            raise ValueError(f"ConstantVelocityPredictor.chance_level must be in (0, 1), got {self.chance_level}")
        if self.calibration == "fitted":
            self._scales.update(load_cv_calibration(self.calibration_file or CALIBRATION_FILE, self.sigma2))
            if self.horizon is not None:
                self.scales_for(self.horizon)

    def scales_for(self, horizon: Horizon) -> Optional[np.ndarray]:
        """Per-step covariance factors (N,) at ``horizon`` (None without calibration; with
        speed bins, the pooled fit, see :meth:`factors_for`)."""
        if self.calibration == "none":
            return None
        return self.calibration_record(horizon).scales_at(self.chance_level)

    def factors_for(self, horizon: Horizon, speeds: np.ndarray) -> Optional[np.ndarray]:
        """Covariance factors (A, N) of agents at speeds (A,) [m/s] (None without calibration)."""
        if self.calibration == "none":
            return None
        return self.calibration_record(horizon).factors(speeds, self.chance_level)

    def calibration_record(self, horizon: Horizon):
        """The fitted ``Calibration`` for ``horizon`` (ValueError naming the file if none)."""
        for cal in self._scales.values():
            if cal.matches(horizon.steps, horizon.dt):
                return cal
        raise ValueError(f"{self.calibration_file or CALIBRATION_FILE}: no constant-velocity calibration for "
                         f"{horizon.steps} x {horizon.dt} s; run `sumo-uasmpc calibrate --predictors constant_velocity`")

    def reset(self) -> None:
        """Nothing to forget (stateless)."""

    @property
    def entropy(self) -> float:
        """The (constant) differential entropy of every step's forecast [nats]: ln(2 pi e sigma2)."""
        return math.log(2.0 * math.pi * math.e * self.sigma2)

    def _forecast(self, positions: np.ndarray, velocities: np.ndarray, horizon: Horizon) -> tuple[np.ndarray, np.ndarray]:
        """Means (A, N, 2) [m] and covariances (A, N, 2, 2) [m^2] for agents with positions
        (A, 2) [m] and velocities (A, 2) [m/s] (the calibration's factors by each one's speed)."""
        t = horizon.dt * np.arange(1, horizon.steps + 1)  # (N,) [s]
        means = positions[:, None, :] + velocities[:, None, :] * t[None, :, None]
        factors = self.factors_for(horizon, np.hypot(velocities[:, 0], velocities[:, 1]))
        var = self.sigma2 * (np.ones((len(positions), horizon.steps)) if factors is None else factors)  # (A, N)
        covs = var[..., None, None] * np.eye(2)  # (A, N, 2, 2)
        return means, covs

    def predict(self, obs: Observation, horizon: Horizon) -> tuple[GMMPrediction, ...]:
        """One single-mode ``GMMPrediction`` per ``obs.agents`` (same order): weights (1,),
        means (1, N, 2) [m] at times dt..N dt, covs (1, N, 2, 2) = sigma2 * I [m^2] (times the
        fitted per-step factors with ``calibration='fitted'``)."""
        if not obs.agents:
            return ()
        pos = np.stack([a.position for a in obs.agents])
        vel = np.stack([a.velocity for a in obs.agents])
        means, covs = self._forecast(pos, vel, horizon)
        a = len(obs.agents)
        return GMMPrediction.batch([ag.agent_id for ag in obs.agents], np.ones((a, 1)), means[:, None],
                                   covs[:, None], horizon.dt)

    def predict_ego(self, ego: EgoState, horizon: Horizon, agent_id: str = "ego") -> GMMPrediction:
        """The same forecast for the ego (the paper's f^EV of the baseline), world frame."""
        means, covs = self._forecast(ego.position[None], ego.velocity[None], horizon)
        return GMMPrediction(agent_id, np.ones(1), means, covs, horizon.dt)


def load_cv_calibration(path: Path, sigma2: float) -> dict:
    """The constant-velocity calibration records of ``path``: {'short' | 'long': Calibration}.
    ValueError naming the file if it is missing, unreadable or fitted for another sigma2."""
    from sumo_uasmpc.prediction.calibration import Calibration

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no constant-velocity calibration file; run "
                         "`sumo-uasmpc calibrate --predictors constant_velocity`")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable calibration file ({exc})") from None
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: not a constant-velocity calibration file")
    out = {}
    for key, rec in data.items():
        cal = Calibration.from_dict(rec, f"{path} [{key}]")
        if cal.sigma2 is None or not math.isclose(cal.sigma2, sigma2, rel_tol=1e-9):
            raise ValueError(f"{path} [{key}]: fitted for sigma2 = {cal.sigma2}, the predictor uses {sigma2}")
        out[key] = cal
    return out
