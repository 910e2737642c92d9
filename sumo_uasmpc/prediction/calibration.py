"""Recalibration of a predictor's uncertainty, per future step: a covariance scale or a level map.

A forecast is calibrated when the highest-density-region level of the ground truth
(``metrics.prediction.hdr_levels``: the forecast's probability mass where its density is lower
than at the point) is uniform on [0, 1]; ECE measures the distance to that. Two methods:

* **Per-step covariance scale** (:func:`fit_step_scales`, method :data:`SCALE`): for every future
  step t separately, the factor s_t that multiplies every covariance of that step
  (Sigma_kt -> s_t Sigma_kt, weights and means unchanged) and minimises that step's ECE
  (``objective='ece'``) or its NLL (``'nll'``) on held-out forecasts (the validation split). It
  fixes a miscalibration of scale, not of shape: a forecast too wide in its core and too narrow
  in its tail (the learned models here) keeps an ECE of 0.08-0.13 at its best factor.
  *Per speed bin* (an option of this method: :func:`fit_binned_scales`, ``speed_edges``): the
  per-step scale fitted separately for the agents in each bin of current speed (for example
  standing, below 0.5 m/s, and moving). A standing agent's future is its present position,
  so a forecast with a control-noise floor is far too wide for it while the moving agents'
  forecasts may be too narrow: one pooled factor per step fits neither, and the pooled
  miscalibration looks like one of shape. Each agent's forecast is scaled by its own bin's
  factors (:meth:`Calibration.factors`).
* **Per-step HDR level map** (:func:`fit_level_map`, method :data:`LEVELS`): g_t,
  the empirical distribution function of the validation levels at step t (piecewise linear in
  log l through ``knots`` quantiles; fitted on log-levels, :func:`mixture_log_levels`, because
  the far tail underflows). The calibrated forecast keeps the raw forecast's nested
  highest-density regions and gives the region of raw level l the mass g_t(l), so its levels
  g_t(l) are uniform on the validation split (any shape of miscalibration) and its density is
  p(x) g_t'(l(x)) (:meth:`Calibration.log_density_gain`). The planner constrains one region, at
  its chance level p, per mode: the calibrated p-region is the raw region of level
  l* = g_t^{-1}(1 - p), which for a Gaussian is its covariance scaled by
  s_t(p) = log(l*) / log(1 - p) (the ellipse d^2 <= -2 log l* against d^2 / s <= -2 log(1 - p)).
  So with a level map the planner sees every mode's covariance of step t times s_t(p)
  (:meth:`Calibration.scales_at`): exact for a single Gaussian (constant velocity), per mode for
  a mixture (whose HDR is not the union of its modes' ellipses). On the shipped models these
  factors at p = 0.95 reach hundreds at 3 s and ~10^4 at 8 s (the 5 % of ground truth furthest
  out lies far outside every mode), which blocks the road; so ``calibrate`` fits the scale by
  default and the level map is the calibration of the forecasts as distributions
  (docs/learned_predictors.md, "Calibration").

The search is a log-spaced grid of factors (``GRID``: 1e-4 .. 50, 12 % apart) refined once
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

__all__ = ["CALIBRATION_VERSION", "GRID", "LEVELS", "SCALE", "Calibration", "MixtureArrays", "fit_binned_scales",
           "fit_level_map", "fit_step_scales", "level_map_nll", "mixture_levels", "mixture_log_levels",
           "scale_prediction", "speed_bin", "step_nll"]

CALIBRATION_VERSION: int = 1
#: The two methods (``Calibration.method``).
SCALE: str = "per-step covariance scale"
LEVELS: str = "per-step HDR level map"
#: Default number of knots of a level map (quantiles at 0, 1/(J-1), ..., 1).
LEVEL_KNOTS: int = 101
#: A mixture's level comes from its draws while at least this many are below the ground truth,
#: else from the analytic tail (``_StepTerms.log_levels``).
TAIL_COUNT: int = 10
#: [nats] The width of the randomisation of log-levels (``mixture_log_levels``).
ATOM_WIDTH: float = 1e-4
#: The chance level a calibration's stored ``scales`` are derived at when none is given (the
#: planner's default ``planner.p``).
DEFAULT_CHANCE_LEVEL: float = 0.95
#: Candidate covariance factors of the first search pass: 12 % apart from 1/50 to 50 (71
#: factors), continued down to 1e-4 with the same ratio (a forecast of a standing agent may be
#: hundreds of times too wide, see :func:`fit_binned_scales`).
_RATIO = math.exp((math.log(50) - math.log(1 / 50)) / 70)
GRID: np.ndarray = np.exp(math.log(1 / 50) + math.log(_RATIO) * np.arange(-47, 71))
#: A speed bin with fewer validation samples than this gets the pooled per-step factors.
MIN_BIN_SAMPLES: int = 100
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

    def select(self, idx: np.ndarray) -> "MixtureArrays":
        """The forecasts at integer indices ``idx``."""
        return MixtureArrays(self.weights[idx], self.means[idx], self.covs[idx])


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
            self.logw = np.log(w)  # (N, K); -inf for absent modes
        self.half_logdet = 0.5 * logdet  # (N, K)
        self.c = self.logw - self.half_logdet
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

    def log_levels(self, rng: np.random.Generator) -> np.ndarray:
        """log HDR level (N,) of each ground-truth point at factor 1, resolved into the far tail
        (what a level map is fitted on and applied to; ``levels`` underflows to 0 there).

        One Gaussian: -d^2 / 2, exact. A mixture: from the S draws, log((below + V) / (S + 1))
        with V ~ U(0, 1) (a randomised count: no ties) while at least ``TAIL_COUNT`` draws are
        below; further out the tail approximation sum_k min(w_k, 2 pi sqrt(det S_k) p(x)) (the
        mass of each mode where it alone is below p(x); exact for one mode, asymptotically exact
        for several), capped at TAIL_COUNT / (S + 1)."""
        out = np.empty(len(self.c))
        one = np.flatnonzero(self.single)
        out[one] = -0.5 * self.a_gt[one, self.top[one]]
        if len(self.multi):
            m = self.multi
            lp_gt = _lse_modes((self.c[m] - 0.5 * self.a_gt[m]).T)  # log p(x) + log 2 pi  (M,)
            cm = self.c[m].T.astype(np.float32)
            terms = [cm[k][:, None] - 0.5 * self.A[k] - self.B[k] - 0.5 * self.C[k] for k in range(len(cm))]
            below = (_lse_modes(terms) < lp_gt[:, None].astype(np.float32)).sum(1)
            draws = self.A.shape[-1]
            body = np.log((below + rng.random(len(m))) / (draws + 1))
            tail = _lse_modes(np.minimum(self.logw[m], lp_gt[:, None] + self.half_logdet[m]).T)
            cap = math.log(TAIL_COUNT / (draws + 1))
            out[m] = np.where(below >= TAIL_COUNT, body, np.minimum(tail, cap))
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


def mixture_log_levels(mix: MixtureArrays, gt: np.ndarray, samples: int = 1000, seed: int = 0) -> np.ndarray:
    """log HDR levels (N, T) of gt (N, T, 2) under the unscaled forecasts, resolved into the far
    tail (``_StepTerms.log_levels``), each lowered by ``ATOM_WIDTH`` x V, V ~ U(0, 1): what a
    level map is fitted on and applied to. The jitter turns an atom of the levels into a narrow
    uniform interval (a stopped vehicle's ground truth is exactly the constant-velocity mean,
    level 1, for 15 % of the 8 s points), so that the map spreads it over its share of [0, 1]
    instead of sending it all to 1, and the calibrated density stays finite there."""
    rng = np.random.default_rng(seed)
    return np.stack([_StepTerms(mix, gt, t, samples, rng).log_levels(rng) - ATOM_WIDTH * rng.random(len(gt))
                     for t in range(mix.steps)], -1)


def fit_level_map(log_levels: np.ndarray, knots: int = LEVEL_KNOTS) -> np.ndarray:
    """The per-step level map of raw log-levels (N, T) (the validation split's, uncalibrated,
    :func:`mixture_log_levels`): (T, knots) log raw levels at the calibrated levels
    u_j = j / (knots - 1), i.e. the u_j quantiles of step t's log-levels, strictly increasing,
    the last 0 (level 1) and the first 1 nat below the smallest seen (so a held-out point a
    little further out still has a density)."""
    lv = np.asarray(log_levels, dtype=float)
    if lv.ndim != 2 or len(lv) < 2 or not np.all(np.isfinite(lv)):
        raise ValueError(f"fit_level_map: log-levels must be finite, (N >= 2, T), got shape {lv.shape}")
    if knots < 3:
        raise ValueError(f"fit_level_map: knots must be >= 3, got {knots}")
    u = np.linspace(0.0, 1.0, knots)
    q = np.quantile(np.minimum(lv, 0.0), u, axis=0).T  # (T, knots)
    q[:, 0] -= 1.0
    q[:, -1] = 0.0
    # strictly increasing where levels tie (a single-Gaussian step never does; counts might)
    return np.minimum(q, 0.0) + 1e-9 * (u - 1.0)


def step_nll(mix: MixtureArrays, gt: np.ndarray, scales: np.ndarray,
             clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR) -> np.ndarray:
    """Per-step NLL (N, T) [nats] of gt under the scaled forecasts (log-density clamped below at
    ``clamp``, as ``metrics.prediction.nll``; its mean over T is that metric)."""
    rng = np.random.default_rng(0)
    return np.stack([_StepTerms(mix, gt, t, 0, rng, with_draws=False).nll(float(scales[t]), clamp)
                     for t in range(mix.steps)], -1)


def level_map_nll(mix: MixtureArrays, gt: np.ndarray, cal: "Calibration", log_levels: np.ndarray,
                  clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR) -> np.ndarray:
    """Per-step NLL (N, T) [nats] of gt under the level-map calibrated forecasts: -(log p(gt) +
    log g_t'(l)) with log_levels (N, T) the raw log-levels of gt (:func:`mixture_log_levels`;
    clamped below as :func:`step_nll`)."""
    with np.errstate(invalid="ignore"):
        lp = -step_nll(mix, gt, np.ones(mix.steps), clamp=None) + cal.log_density_gain(log_levels)
    return -(lp if clamp is None else np.maximum(lp, clamp))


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


def speed_bin(speeds, edges: Sequence[float]) -> np.ndarray:
    """Bin index (same shape as ``speeds`` [m/s]) for the strictly increasing ``edges`` [m/s]:
    0 below the first edge, ..., len(edges) from the last one on."""
    return np.digitize(np.asarray(speeds, dtype=float), np.asarray(edges, dtype=float))


def fit_binned_scales(mix: MixtureArrays, gt: np.ndarray, speeds: np.ndarray, edges: Sequence[float],
                      objective: Objective = "ece", samples: int = 200, seed: int = 0,
                      pooled: Optional[np.ndarray] = None, progress: bool = False,
                      ) -> tuple[np.ndarray, list[int]]:
    """Per-step factors per speed bin: (len(edges) + 1, T) and the sample count of each bin.

    ``speeds`` (N,) [m/s]: each sample's current speed; each bin's factors are
    :func:`fit_step_scales` on that bin's samples alone; a bin with fewer than
    ``MIN_BIN_SAMPLES`` gets ``pooled`` (the fit on all samples, computed if not given)."""
    speeds = np.asarray(speeds, dtype=float)
    gt = np.asarray(gt, dtype=float)
    if speeds.shape != (len(gt),):
        raise ValueError(f"fit_binned_scales: {speeds.shape} speeds for {len(gt)} samples")
    bins = speed_bin(speeds, edges)
    out, counts = [], []
    for b in range(len(edges) + 1):
        idx = np.flatnonzero(bins == b)
        counts.append(int(len(idx)))
        if len(idx) < MIN_BIN_SAMPLES:
            if pooled is None:
                pooled = fit_step_scales(mix, gt, objective, samples, seed)[0]
            out.append(np.asarray(pooled, dtype=float))
            continue
        out.append(fit_step_scales(mix.select(idx), gt[idx], objective, samples, seed, progress)[0])
    return np.stack(out), counts


@dataclass(frozen=True)
class Calibration:
    """A fitted recalibration of one predictor at one horizon.

    scales (T,): factor of every covariance of future step t (before the planner's alpha); for
    a level map, the factors at chance level ``level`` (:meth:`scales_at` derives them at any
    other); steps, dt [s]: the horizon it was fitted for; objective: 'ece' | 'nll' (scale
    method); mode_rule: the ``ModeRule`` (as a dict) of the forecasts it was fitted on; sigma2
    [m^2]: the constant-velocity variance it was fitted for (None for learned predictors);
    fitted_on and metrics: where it was fitted and the validation ECE/NLL before and after;
    method: :data:`SCALE` or :data:`LEVELS`; log_levels (T, J): the level map's knots (log raw
    levels at the calibrated levels j / (J - 1), :func:`fit_level_map`; empty for the scale
    method); level: the chance level ``scales`` were derived at (level map only);
    speed_edges [m/s] (strictly increasing, > 0) and bin_scales (len(speed_edges) + 1 rows of T
    factors): the factors per bin of the agent's current speed (:func:`fit_binned_scales`;
    scale method only; empty: the same ``scales`` for every agent). With bins, ``scales`` is
    the pooled fit, kept for reports.
    """

    scales: tuple[float, ...]
    steps: int
    dt: float
    objective: str = "ece"
    mode_rule: dict = field(default_factory=dict)
    sigma2: Optional[float] = None
    fitted_on: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    method: str = SCALE
    version: int = CALIBRATION_VERSION
    log_levels: tuple[tuple[float, ...], ...] = ()
    level: Optional[float] = None
    speed_edges: tuple[float, ...] = ()
    bin_scales: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.scales)
        if len(scales) != self.steps or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"Calibration.scales: expected {self.steps} positive factors, got {self.scales!r}")
        object.__setattr__(self, "scales", scales)
        if self.method not in (SCALE, LEVELS):
            raise ValueError(f"Calibration.method: {self.method!r} is neither {SCALE!r} nor {LEVELS!r}")
        edges = tuple(float(e) for e in self.speed_edges)
        rows = tuple(tuple(float(s) for s in row) for row in self.bin_scales)
        if edges or rows:
            if self.method != SCALE:
                raise ValueError("Calibration.speed_edges: speed bins are for the per-step covariance scale only")
            if not all(math.isfinite(e) and e > 0 for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
                raise ValueError(f"Calibration.speed_edges: expected strictly increasing positive speeds, got {edges!r}")
            if (not edges or len(rows) != len(edges) + 1
                    or not all(len(r) == self.steps and all(math.isfinite(s) and s > 0 for s in r) for r in rows)):
                raise ValueError(f"Calibration.bin_scales: expected {len(edges) + 1} rows of {self.steps} positive "
                                 f"factors, got {self.bin_scales!r}")
        object.__setattr__(self, "speed_edges", edges)
        object.__setattr__(self, "bin_scales", rows)
        if self.method == SCALE:
            if self.log_levels:
                raise ValueError("Calibration.log_levels: a per-step covariance scale has no level map")
            return
        q = np.asarray(self.log_levels, dtype=float)
        if (q.ndim != 2 or q.shape[0] != self.steps or q.shape[1] < 3 or not np.all(np.isfinite(q))
                or np.any(np.diff(q, axis=1) <= 0) or np.any(q[:, -1] != 0.0)):
            raise ValueError(f"Calibration.log_levels: expected {self.steps} rows of >= 3 strictly increasing "
                             "log-levels ending at 0")
        if self.level is None or not 0.0 < float(self.level) < 1.0:
            raise ValueError(f"Calibration.level: a chance level in (0, 1) is needed, got {self.level!r}")
        object.__setattr__(self, "log_levels", tuple(tuple(float(v) for v in row) for row in q))
        object.__setattr__(self, "level", float(self.level))

    def to_dict(self) -> dict:
        out = {"version": self.version, "method": self.method, "objective": self.objective,
               "scales": list(self.scales), "steps": self.steps, "dt": self.dt, "mode_rule": dict(self.mode_rule),
               "sigma2": self.sigma2, "fitted_on": dict(self.fitted_on), "metrics": dict(self.metrics)}
        if self.method == LEVELS:
            out.update(log_levels=[list(row) for row in self.log_levels], level=self.level)
        if self.speed_edges:
            out.update(speed_edges=list(self.speed_edges), bin_scales=[list(row) for row in self.bin_scales])
        return out

    def factors(self, speeds, p: float = DEFAULT_CHANCE_LEVEL) -> np.ndarray:
        """Covariance factors (A, T) for agents at current speeds (A,) [m/s]: the row of each
        agent's speed bin, or :meth:`scales_at` ``p`` for every agent without bins."""
        v = np.atleast_1d(np.asarray(speeds, dtype=float))
        if not self.speed_edges:
            return np.broadcast_to(self.scales_at(p), (len(v), self.steps)).copy()
        return np.asarray(self.bin_scales)[speed_bin(v, self.speed_edges)]

    def _knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(u (J,), log-level knots (T, J)) of a level map."""
        q = np.asarray(self.log_levels)
        return np.linspace(0.0, 1.0, q.shape[1]), q

    def scales_at(self, p: float) -> np.ndarray:
        """Covariance factors (T,) that make each Gaussian mode's chance-level-``p`` ellipse the
        calibrated p-region: the stored factors for the scale method (one factor serves every
        level), s_t(p) = log(g_t^{-1}(1 - p)) / log(1 - p) for a level map."""
        if self.method == SCALE:
            return np.asarray(self.scales)
        if not 0.0 < p < 1.0:
            raise ValueError(f"chance level must be in (0, 1), got {p}")
        u, q = self._knots()
        log_raw = np.array([np.interp(1.0 - p, u, row) for row in q])  # log l*, l* = g_t^{-1}(1 - p)
        return log_raw / math.log(1.0 - p)

    def map_levels(self, log_levels: np.ndarray) -> np.ndarray:
        """Calibrated levels g_t(l) (N, T) of raw log-levels (N, T) (:func:`mixture_log_levels`;
        for the scale method, whose levels are those of the scaled forecasts, just exp)."""
        lv = np.asarray(log_levels, dtype=float)
        if self.method == SCALE:
            return np.exp(lv)
        u, q = self._knots()
        return np.stack([np.interp(lv[:, t], q[t], u) for t in range(self.steps)], -1)

    def log_density_gain(self, log_levels: np.ndarray) -> np.ndarray:
        """log g_t'(l) (N, T) at raw log-levels (N, T): the calibrated density is the raw one
        times g_t'(l(x)); g_t is piecewise linear in log l, so g_t'(l) = slope / l with the slope
        du / d(log l) of the knot interval (-inf below the first knot, where g_t = 0). 0 for
        the scale method."""
        lv = np.asarray(log_levels, dtype=float)
        if self.method == SCALE:
            return np.zeros_like(lv)
        u, q = self._knots()
        log_slope = np.log(np.diff(u)[None, :] / np.diff(q, axis=1))  # (T, J - 1)
        out = np.empty_like(lv)
        for t in range(self.steps):
            j = np.clip(np.searchsorted(q[t], lv[:, t], side="right") - 1, 0, q.shape[1] - 2)
            out[:, t] = np.where(lv[:, t] < q[t, 0], -np.inf, log_slope[t, j] - lv[:, t])
        return out

    @staticmethod
    def from_dict(data: dict, source: str = "<calibration>") -> "Calibration":
        """Read a stored record; ValueError naming ``source`` if it is not a valid one."""
        try:
            if int(data["version"]) != CALIBRATION_VERSION:
                raise ValueError(f"version {data['version']} is not {CALIBRATION_VERSION}")
            return Calibration(tuple(data["scales"]), int(data["steps"]), float(data["dt"]), str(data["objective"]),
                               dict(data.get("mode_rule") or {}), data.get("sigma2"), dict(data.get("fitted_on") or {}),
                               dict(data.get("metrics") or {}), str(data.get("method", SCALE)),
                               log_levels=tuple(tuple(row) for row in data.get("log_levels") or ()),
                               level=data.get("level"), speed_edges=tuple(data.get("speed_edges") or ()),
                               bin_scales=tuple(tuple(row) for row in data.get("bin_scales") or ()))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: not a valid calibration record ({exc}); run `sumo-uasmpc calibrate` again") from None

    def matches(self, steps: int, dt: float) -> bool:
        return self.steps == steps and math.isclose(self.dt, dt, abs_tol=1e-9)


def scale_prediction(pred: GMMPrediction, scales: Sequence[float]) -> GMMPrediction:
    """``pred`` with every covariance of step t multiplied by ``scales[t]`` (for example one
    agent's row of :meth:`Calibration.factors`)."""
    s = np.asarray(scales, dtype=float)
    if s.shape != (pred.steps,):
        raise ValueError(f"{len(s)} calibration factors for a {pred.steps}-step forecast")
    return GMMPrediction(pred.agent_id, pred.weights, pred.means, pred.covs * s[None, :, None, None], pred.dt)
