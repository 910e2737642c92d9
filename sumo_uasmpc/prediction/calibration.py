"""Recalibration of a predictor's uncertainty: one covariance scale per future step.

A forecast is calibrated when the highest-density-region level of the ground truth
(``metrics.prediction.hdr_levels``) is uniform on [0, 1]; ECE measures the distance to that.
:func:`fit_step_scales` finds, for every future step t separately, the factor s_t that
multiplies every covariance of that step (Sigma_kt -> s_t Sigma_kt, weights and means
unchanged) and minimises that step's ECE (``objective='ece'``) or its NLL (``'nll'``) on held-out
forecasts (the validation split). One global factor cannot fix a forecast whose miscalibration
grows with the horizon; per-step factors can, and they keep each forecast a GMM, which is what
the planner needs (a map of the levels alone would not change the covariances it constrains).

The search is a log-spaced grid of factors (``GRID``: 1/50 .. 50, 12 % apart) refined once
around the best value (21 factors over one grid spacing either side, ~1 % apart). Mixture levels are estimated with common random numbers (the same
component draws and standard-normal draws for every candidate factor), so the objective is a
deterministic function of the factor (:class:`_StepTerms`); single-Gaussian levels are exact
(exp(-d^2 / (2 s))).

:class:`Calibration` is the fitted record (stored in a learned checkpoint's ``calibration``
entry, or for constant velocity in ``checkpoints/constant_velocity_calibration.json``);
:func:`scale_prediction` applies it to a ``GMMPrediction``. Arrays only (numpy): weights (N, K),
means (N, K, T, 2) [m], covs (N, K, T, 2, 2) [m^2], ground truth (N, T, 2) [m].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from sumo_uasmpc.metrics.prediction import NLL_LOG_DENSITY_FLOOR, ece_from_levels
from sumo_uasmpc.types import GMMPrediction

__all__ = ["CALIBRATION_VERSION", "GRID", "Calibration", "MixtureArrays", "fit_step_scales", "mixture_levels",
           "scale_prediction", "step_nll"]

CALIBRATION_VERSION: int = 1
#: Candidate covariance factors of the first search pass.
GRID: np.ndarray = np.exp(np.linspace(math.log(1 / 50), math.log(50), 71))
_LOG_2PI = math.log(2.0 * math.pi)

Objective = Literal["ece", "nll"]


@dataclass(frozen=True)
class MixtureArrays:
    """N forecasts as padded arrays: weights (N, K) (0 for an absent mode), means (N, K, T, 2)
    [m], covs (N, K, T, 2, 2) [m^2]."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    @staticmethod
    def from_predictions(preds: Sequence[GMMPrediction]) -> "MixtureArrays":
        """Stack forecasts with possibly different mode counts (padding with zero weights and
        copies of the first mode)."""
        k = max(p.num_modes for p in preds)
        n, t = len(preds), preds[0].steps
        w = np.zeros((n, k))
        m = np.zeros((n, k, t, 2))
        c = np.broadcast_to(np.eye(2), (n, k, t, 2, 2)).copy()
        for i, p in enumerate(preds):
            j = p.num_modes
            w[i, :j], m[i, :j], c[i, :j] = p.weights, p.means, p.covs
            m[i, j:], c[i, j:] = p.means[0], p.covs[0]
        return MixtureArrays(w, m, c)

    @property
    def steps(self) -> int:
        return self.means.shape[2]


def _inverse(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses (..., 2, 2) and log-determinants (...) of 2x2 covariances."""
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * d - b * b
    inv = np.stack([np.stack([d, -b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]
    return inv, np.log(det)


def _quad(inv: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u^T inv v for inv (..., 2, 2), u, v (..., 2) -> (...)."""
    return (inv[..., 0, 0] * u[..., 0] * v[..., 0] + inv[..., 0, 1] * (u[..., 0] * v[..., 1] + u[..., 1] * v[..., 0])
            + inv[..., 1, 1] * u[..., 1] * v[..., 1])


class _StepTerms:
    """Everything of one future step that does not depend on the factor s.

    Scaling every covariance by s scales each squared Mahalanobis distance of a point by 1/s,
    and a draw of the scaled mixture is mu_c + sqrt(s) L_c z, so its distance to mode k is
    A/s + 2 B/sqrt(s) + C with A = d^T S_k^-1 d (d = mu_c - mu_k), B = d^T S_k^-1 L_c z and
    C = z^T L_c^T S_k^-1 L_c z. The normaliser -log(2 pi s) is common to every mode and point
    and cancels in the density comparisons of a level. So A, B, C (N, S, K) are computed once
    per step and every candidate factor costs a few elementwise operations (common random
    numbers: the same component and standard-normal draws for every factor).
    """

    def __init__(self, mix: MixtureArrays, gt: np.ndarray, step: int, samples: int, rng: np.random.Generator,
                 with_draws: bool = True) -> None:
        w = mix.weights
        mean, cov = mix.means[:, :, step], mix.covs[:, :, step]  # (N, K, 2), (N, K, 2, 2)
        inv, logdet = _inverse(cov)
        with np.errstate(divide="ignore"):
            self.c = np.log(w) - 0.5 * logdet  # (N, K); -inf for absent modes
        dg = gt[:, step][:, None, :] - mean  # (N, K, 2)
        self.a_gt = _quad(inv, dg, dg)  # (N, K)
        self.single = (w > 0).sum(-1) == 1
        self.top = w.argmax(-1)
        self.multi = np.flatnonzero(~self.single)
        if not with_draws or len(self.multi) == 0:
            return
        m = self.multi
        wm, mm, cm, im = w[m], mean[m], cov[m], inv[m]
        cum = np.cumsum(wm, -1)
        u = rng.random((len(m), samples)) * cum[:, -1:]
        comp = np.minimum((u[:, :, None] > cum[:, None, :]).sum(-1), wm.shape[1] - 1)  # (M, S)
        z = rng.standard_normal((len(m), samples, 2))
        rows = np.arange(len(m))[:, None]
        lz = np.einsum("msij,msj->msi", np.linalg.cholesky(cm)[rows, comp], z)  # (M, S, 2): L_c z
        d = mm[rows, comp][:, :, None, :] - mm[:, None, :, :]  # (M, S, K, 2): mu_c - mu_k
        ik = im[:, None, :, :, :]
        # stored mode-major (K, M, S): the sums over modes below are K elementwise passes
        self.A = np.ascontiguousarray(np.moveaxis(_quad(ik, d, d), -1, 0), dtype=np.float32)
        self.B = np.ascontiguousarray(np.moveaxis(_quad(ik, d, lz[:, :, None, :]), -1, 0), dtype=np.float32)
        self.C = np.ascontiguousarray(np.moveaxis(_quad(ik, lz[:, :, None, :], lz[:, :, None, :]), -1, 0),
                                      dtype=np.float32)

    def levels(self, s: float) -> np.ndarray:
        """HDR level (N,) of each ground-truth point at factor s."""
        out = np.empty(len(self.c))
        one = np.flatnonzero(self.single)
        out[one] = np.exp(-0.5 * self.a_gt[one, self.top[one]] / s)  # exact for one Gaussian
        if len(self.multi):
            m = self.multi
            cm = self.c[m].T.astype(np.float32)  # (K, M)
            lp_gt = _lse_modes(cm - 0.5 * self.a_gt[m].T.astype(np.float32) / s)  # (M,)
            f_a, f_b = np.float32(-0.5 / s), np.float32(-1.0 / math.sqrt(s))
            terms = [cm[k][:, None] + f_a * self.A[k] + f_b * self.B[k] - 0.5 * self.C[k] for k in range(len(cm))]
            out[m] = (_lse_modes(terms) < lp_gt[:, None]).mean(1)
        return out

    def nll(self, s: float, clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR) -> np.ndarray:
        """-max(log p_s(gt), clamp) (N,) [nats] at factor s."""
        lp = _lse_modes((self.c - 0.5 * self.a_gt / s).T) - _LOG_2PI - math.log(s)
        return -(lp if clamp is None else np.maximum(lp, clamp))


def _lse_modes(x) -> np.ndarray:
    """log sum_k exp(x[k]) over the first axis (an array or a list of K equal-shape arrays),
    by K elementwise passes (numpy's reductions over a short last axis are slow)."""
    top = x[0]
    for xk in x[1:]:
        top = np.maximum(top, xk)
    total = np.zeros_like(top)
    for xk in x:
        total += np.exp(xk - top)
    return top + np.log(total)


def mixture_levels(mix: MixtureArrays, gt: np.ndarray, scales: np.ndarray, samples: int = 200,
                   seed: int = 0) -> np.ndarray:
    """HDR levels (N, T) of the ground truth gt (N, T, 2) under the forecasts with step t's
    covariances multiplied by scales[t] (T,): exact for single-mode rows, else the fraction of
    ``samples`` draws with a lower mixture density than the ground truth."""
    rng = np.random.default_rng(seed)
    return np.stack([_StepTerms(mix, gt, t, samples, rng).levels(float(scales[t])) for t in range(mix.steps)], -1)


def step_nll(mix: MixtureArrays, gt: np.ndarray, scales: np.ndarray,
             clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR) -> np.ndarray:
    """Per-step NLL (N, T) [nats] of gt under the scaled forecasts (log-density clamped below at
    ``clamp``, as ``metrics.prediction.nll``; its mean over T is that metric)."""
    rng = np.random.default_rng(0)
    return np.stack([_StepTerms(mix, gt, t, 0, rng, with_draws=False).nll(float(scales[t]), clamp)
                     for t in range(mix.steps)], -1)


def fit_step_scales(mix: MixtureArrays, gt: np.ndarray, objective: Objective = "ece", samples: int = 200,
                    seed: int = 0, progress: bool = False) -> tuple[np.ndarray, dict]:
    """Per-step covariance factors (T,) minimising each step's ``objective`` on (mix, gt).

    Returns ``(scales, info)`` with ``info`` = {'before': per-step objective at factor 1,
    'after': at the fitted factors} (lists of T floats).
    """
    from tqdm.auto import tqdm

    if objective not in ("ece", "nll"):
        raise ValueError(f"objective must be 'ece' or 'nll', got {objective!r}")
    gt = np.asarray(gt, dtype=float)
    rng = np.random.default_rng(seed)
    ratio = GRID[1] / GRID[0]
    fine = np.exp(np.linspace(-math.log(ratio), math.log(ratio), 21))
    scales, before, after = [], [], []
    for t in tqdm(range(mix.steps), desc="calibrate", unit="step", disable=not progress):
        terms = _StepTerms(mix, gt, t, samples, rng, with_draws=objective == "ece")

        def value(s: float) -> float:
            if objective == "nll":
                return float(terms.nll(s).mean())
            return ece_from_levels(terms.levels(s))[0]

        coarse = GRID[int(np.argmin([value(g) for g in GRID]))]
        cands = coarse * fine
        vals = [value(c) for c in cands]
        best = float(cands[int(np.argmin(vals))])
        scales.append(best)
        before.append(value(1.0))
        after.append(min(vals))
    return np.array(scales), {"before": before, "after": after}


@dataclass(frozen=True)
class Calibration:
    """A fitted recalibration of one predictor at one horizon.

    scales (T,): factor of every covariance of future step t (before the planner's alpha);
    steps, dt [s]: the horizon it was fitted for; objective: 'ece' | 'nll'; mode_rule: the
    ``ModeRule`` (as a dict) of the forecasts it was fitted on; sigma2 [m^2]: the
    constant-velocity variance it was fitted for (None for learned predictors); fitted_on and
    metrics: where it was fitted and the validation ECE/NLL before and after.
    """

    scales: tuple[float, ...]
    steps: int
    dt: float
    objective: str = "ece"
    mode_rule: dict = field(default_factory=dict)
    sigma2: Optional[float] = None
    fitted_on: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    method: str = "per-step covariance scale"
    version: int = CALIBRATION_VERSION

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.scales)
        if len(scales) != self.steps or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"Calibration.scales: expected {self.steps} positive factors, got {self.scales!r}")
        object.__setattr__(self, "scales", scales)

    def to_dict(self) -> dict:
        return {"version": self.version, "method": self.method, "objective": self.objective,
                "scales": list(self.scales), "steps": self.steps, "dt": self.dt, "mode_rule": dict(self.mode_rule),
                "sigma2": self.sigma2, "fitted_on": dict(self.fitted_on), "metrics": dict(self.metrics)}

    @staticmethod
    def from_dict(data: dict, source: str = "<calibration>") -> "Calibration":
        """Read a stored record; ValueError naming ``source`` if it is not a valid one."""
        try:
            if int(data["version"]) != CALIBRATION_VERSION:
                raise ValueError(f"version {data['version']} is not {CALIBRATION_VERSION}")
            return Calibration(tuple(data["scales"]), int(data["steps"]), float(data["dt"]), str(data["objective"]),
                               dict(data.get("mode_rule") or {}), data.get("sigma2"), dict(data.get("fitted_on") or {}),
                               dict(data.get("metrics") or {}), str(data.get("method", "per-step covariance scale")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: not a valid calibration record ({exc}); run `sumo-uasmpc calibrate` again") from None

    def matches(self, steps: int, dt: float) -> bool:
        return self.steps == steps and math.isclose(self.dt, dt, abs_tol=1e-9)


def scale_prediction(pred: GMMPrediction, scales: Sequence[float]) -> GMMPrediction:
    """``pred`` with every covariance of step t multiplied by ``scales[t]``."""
    s = np.asarray(scales, dtype=float)
    if s.shape != (pred.steps,):
        raise ValueError(f"{len(s)} calibration factors for a {pred.steps}-step forecast")
    return GMMPrediction(pred.agent_id, pred.weights, pred.means, pred.covs * s[None, :, None, None], pred.dt)
