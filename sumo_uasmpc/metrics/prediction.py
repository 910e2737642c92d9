"""Prediction metrics of GMM forecasts against logged ground truth (the paper's Table II).

Every single-prediction metric takes a :class:`~sumo_uasmpc.types.GMMPrediction` (weights (K,),
means (K, T, 2) [m], covs (K, T, 2, 2) [m^2]) and the ground-truth future positions ``gt``
(T, 2) [m] of the same agent at the same times, and returns one float. The ``*_batch``
helpers apply them to many predictions (one per agent and step) and return one value per
prediction, ready for :func:`summarise` (mean ± standard error over agents, as in the
tables). ECE is one aggregate over all ground-truth points, as in the paper.

Definitions (see ``docs/prediction_metrics.md``):

* ``min_ade`` / ``min_fde``: over the ``k`` most probable component **means** (not samples).
* ``nll``: -mean over time of the per-step mixture log-density, clamped below at -20.
* ``entropy``: differential entropy of each Gaussian component, weighted by mode probability.
* ``ece``: Ivanovic & Harrison (2023) calibration error from highest-density-region levels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, Optional

import numpy as np

from sumo_uasmpc.types import GMMPrediction

__all__ = [
    "NLL_LOG_DENSITY_FLOOR",
    "calibration_curve",
    "ece",
    "ece_from_levels",
    "entropy",
    "entropy_batch",
    "evaluate_predictions",
    "hdr_levels",
    "min_ade",
    "min_ade_batch",
    "min_fde",
    "min_fde_batch",
    "nll",
    "nll_batch",
    "summarise",
]

#: Lower bound on the per-step log-density in :func:`nll` (Trajectron++'s
#: ``log_pdf_lower_bound`` in ``compute_kde_nll``).
NLL_LOG_DENSITY_FLOOR: float = -20.0

_LOG_2PI = math.log(2.0 * math.pi)
_LOG_2PI_E = math.log(2.0 * math.pi * math.e)


# ----------------------------------------------------------------------------- helpers


def _check_gt(pred: GMMPrediction, gt) -> np.ndarray:
    """``gt`` as a float array (T, 2) matching ``pred.steps``; ValueError otherwise."""
    arr = np.asarray(gt, dtype=float)
    if arr.shape != (pred.steps, 2):
        raise ValueError(
            f"ground truth for {pred.agent_id!r}: expected shape ({pred.steps}, 2), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"ground truth for {pred.agent_id!r} contains non-finite values")
    return arr


def _check_pairs(preds: Sequence[GMMPrediction], gts: Sequence) -> None:
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predictions but {len(gts)} ground truths")


def _mixture_log_density(pred: GMMPrediction, x: np.ndarray) -> np.ndarray:
    """Per-step mixture log-density at points x (T, S, 2) [m] -> (T, S).

    At step t the marginal is sum_k w_k N(mu_kt, Sigma_kt). The inverse-covariance entries
    and normalising constants are computed once per (k, t), not per point: this is the hot
    loop of the sampled ECE.
    """
    cov = pred.covs
    a, b, d = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]  # (K, T)
    det = a * d - b * b
    with np.errstate(divide="ignore"):  # zero-weight modes -> -inf, never the max below
        log_c = np.log(pred.weights)[:, None] - _LOG_2PI - 0.5 * np.log(det)  # (K, T)
    ia, ib, id_ = (d / det)[..., None], (-b / det)[..., None], (a / det)[..., None]
    x0, x1 = np.ascontiguousarray(x[..., 0]), np.ascontiguousarray(x[..., 1])
    dx = x0[None] - pred.means[:, :, None, 0]  # (K, T, S)
    dy = x1[None] - pred.means[:, :, None, 1]
    # comp = log_c - 0.5 (ia dx^2 + 2 ib dx dy + id dy^2), in place (fewer temporaries)
    comp = dx * dy
    comp *= -ib
    dx *= dx
    dx *= -0.5 * ia
    comp += dx
    dy *= dy
    dy *= -0.5 * id_
    comp += dy
    comp += log_c[..., None]
    top = comp.max(axis=0)  # finite: at least one weight is > 0
    comp -= top
    np.exp(comp, out=comp)
    return top + np.log(comp.sum(axis=0))


def _sample_mixture(pred: GMMPrediction, samples: int, rng: np.random.Generator) -> np.ndarray:
    """``samples`` draws from each step's marginal mixture -> (T, S, 2) [m].

    Steps are sampled independently: only the per-step marginals matter for HDR levels.
    """
    k, t = pred.num_modes, pred.steps
    comp = rng.choice(k, size=(t, samples), p=pred.weights)  # (T, S)
    chol = np.linalg.cholesky(pred.covs)  # (K, T, 2, 2)
    steps = np.arange(t)[:, None]
    z = rng.standard_normal((t, samples, 2))
    return pred.means[comp, steps] + np.einsum("tsij,tsj->tsi", chol[comp, steps], z)


# ----------------------------------------------------------------------------- displacement


def _top_k_means(pred: GMMPrediction, k: int) -> np.ndarray:
    """Means (k', T, 2) of the k most probable modes (k' = min(k, K)); stable on ties."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    order = np.argsort(-pred.weights, kind="stable")[:k]
    return pred.means[order]


def min_ade(pred: GMMPrediction, gt, k: int = 5) -> float:
    """minADE_k [m]: the smallest average displacement between ``gt`` (T, 2) [m] and the
    **means** of the ``k`` most probable modes (all modes if K < k).

    Modes beyond the top ``k`` by probability are ignored even when closer; ties in
    probability keep the original mode order.
    """
    gt = _check_gt(pred, gt)
    dist = np.linalg.norm(_top_k_means(pred, k) - gt[None], axis=-1)  # (k, T)
    return float(dist.mean(axis=1).min())


def min_fde(pred: GMMPrediction, gt, k: int = 5) -> float:
    """minFDE_k [m]: the smallest final-step displacement between ``gt`` (T, 2) [m] and the
    **means** of the ``k`` most probable modes. The best mode is chosen independently of
    :func:`min_ade`'s (the usual convention)."""
    gt = _check_gt(pred, gt)
    final = np.linalg.norm(_top_k_means(pred, k)[:, -1] - gt[-1], axis=-1)  # (k,)
    return float(final.min())


# ----------------------------------------------------------------------------- likelihood


def nll(pred: GMMPrediction, gt, clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR) -> float:
    """Average negative log-likelihood [nats, positions in m] of ``gt`` (T, 2) under ``pred``.

    ``-(1/T) sum_t max(log p_t(y_t), clamp)`` with ``p_t`` the mixture density of step t.
    What is clamped is the per-step log-density, from below, at ``clamp`` (default -20, as
    ``log_pdf_lower_bound`` in Trajectron++'s ``compute_kde_nll``; there it is applied to a KDE
    of samples, here to the analytic mixture), so that a single ground-truth point far outside
    the predicted distribution adds at most 20 nats instead of dominating the average. Each
    prediction's NLL is therefore <= -clamp. ``clamp=None`` disables it.
    """
    gt = _check_gt(pred, gt)
    log_p = _mixture_log_density(pred, gt[:, None, :])[:, 0]  # (T,)
    if clamp is not None:
        log_p = np.maximum(log_p, clamp)
    return float(-log_p.mean())


def entropy(pred: GMMPrediction, weighted: bool = True) -> float:
    """Average component entropy [nats, positions in m]: the differential entropy
    ``0.5 ln((2 pi e)^2 det Sigma_kt)`` of each Gaussian component, averaged over time and over
    components.

    ``weighted=True`` (default) weights components by their mode probability, i.e. the
    conditional entropy H(Y_t | mode), so that the many negligible modes of a CVAE with a
    large discrete latent do not dominate; ``weighted=False`` is the plain mean over the K
    components. Both agree for a single-mode prediction (e.g. constant velocity with
    ``sigma2 * I``: ``ln(2 pi e sigma2)`` ~ -1.074 for sigma2 = 0.02).
    """
    cov = pred.covs
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]  # (K, T)
    h = _LOG_2PI_E + 0.5 * np.log(det)  # = 0.5 ln((2 pi e)^2 det)
    per_mode = h.mean(axis=1)  # (K,)
    return float(pred.weights @ per_mode if weighted else per_mode.mean())


# ----------------------------------------------------------------------------- calibration


def hdr_levels(
    pred: GMMPrediction,
    gt,
    samples: int = 1000,
    rng: Optional[np.random.Generator] = None,
    method: Literal["auto", "exact", "sample"] = "auto",
) -> np.ndarray:
    """Probability level of each ground-truth point: the predicted probability mass of the
    region where the step's density is lower than at ``gt[t]`` -> (T,) in [0, 1].

    Equivalently 1 - the mass of the smallest highest-density region containing the point:
    ~1 at the mode, ~0 far out; uniform on [0, 1] when the forecast is calibrated.

    * ``exact`` (single Gaussian): ``exp(-d^2 / 2)`` with d^2 the squared Mahalanobis distance,
      i.e. ``1 - chi2_2.cdf(d^2)``, the mass outside the ellipse through the point.
    * ``sample`` (mixture): the fraction of ``samples`` draws from the step's mixture whose
      mixture density is lower than the density at ``gt[t]``; standard error
      <= 0.5 / sqrt(samples). ``rng`` defaults to ``default_rng(0)``.
    * ``auto``: ``exact`` when only one mode has non-zero weight, else ``sample``.
    """
    gt = _check_gt(pred, gt)
    active = np.flatnonzero(pred.weights > 0)
    if method == "auto":
        method = "exact" if len(active) == 1 else "sample"
    if method == "exact":
        if len(active) != 1:
            raise ValueError("hdr_levels(method='exact') needs a single-mode prediction")
        m = active[0]
        cov = pred.covs[m]
        a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        dx, dy = (gt - pred.means[m]).T
        d2 = (d * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / (a * d - b * b)
        return np.exp(-0.5 * d2)
    if method != "sample":
        raise ValueError(f"method must be 'auto', 'exact' or 'sample', got {method!r}")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    rng = np.random.default_rng(0) if rng is None else rng
    pts = np.concatenate([_sample_mixture(pred, samples, rng), gt[:, None, :]], axis=1)
    log_p = _mixture_log_density(pred, pts)  # (T, S + 1); the last column is the gt
    return (log_p[:, :-1] < log_p[:, -1:]).mean(axis=1)


def ece_from_levels(levels, n_thresholds: int = 101) -> tuple[float, np.ndarray, np.ndarray]:
    """ECE from probability levels (any shape, flattened) -> (ece, tau, y).

    tau = linspace(0, 1, n_thresholds); y(tau) = fraction of levels >= tau; ECE = mean over
    tau of |tau + y(tau) - 1| / sqrt(2), the mean orthogonal distance of (tau, y) to the ideal
    line y = 1 - tau from (0, 1) to (1, 0).
    """
    lv = np.sort(np.ravel(np.asarray(levels, dtype=float)))
    if lv.size == 0:
        raise ValueError("ece needs at least one ground-truth point")
    if n_thresholds < 2:
        raise ValueError(f"n_thresholds must be >= 2, got {n_thresholds}")
    tau = np.linspace(0.0, 1.0, n_thresholds)
    y = 1.0 - np.searchsorted(lv, tau, side="left") / lv.size  # fraction >= tau
    return float(np.mean(np.abs(tau + y - 1.0)) / math.sqrt(2.0)), tau, y


def _all_levels(preds, gts, samples: int, seed: int) -> np.ndarray:
    _check_pairs(preds, gts)
    rng = np.random.default_rng(seed)
    return np.concatenate([hdr_levels(p, g, samples, rng) for p, g in zip(preds, gts)])


def calibration_curve(
    preds: Sequence[GMMPrediction],
    gts: Sequence,
    n_thresholds: int = 101,
    samples: int = 1000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """The calibration curve (tau, y(tau)), both (n_thresholds,), over every ground-truth point
    of every prediction; calibrated forecasts lie on y = 1 - tau. Arguments as :func:`ece`."""
    _, tau, y = ece_from_levels(_all_levels(preds, gts, samples, seed), n_thresholds)
    return tau, y


def ece(
    preds: Sequence[GMMPrediction],
    gts: Sequence,
    n_thresholds: int = 101,
    samples: int = 1000,
    seed: int = 0,
) -> float:
    """Expected calibration error (Ivanovic & Harrison 2023), one aggregate over all points.

    preds: predictions; gts: matching ground truths, each (T_i, 2) [m]. Every ground-truth
    point (each agent, each step) gets its :func:`hdr_levels` level (exact for single-mode
    predictions, else from ``samples`` draws per step with ``default_rng(seed)``), then
    :func:`ece_from_levels`. 0 = calibrated; over-confident and under-confident forecasts
    both increase it (at most about 0.35). At the default 1000 samples the Monte-Carlo noise
    in the levels changes ECE by < 0.01 (checked against exact single-Gaussian levels).
    """
    return ece_from_levels(_all_levels(preds, gts, samples, seed), n_thresholds)[0]


# ----------------------------------------------------------------------------- batches


def min_ade_batch(preds: Sequence[GMMPrediction], gts: Sequence, k: int = 5) -> np.ndarray:
    """:func:`min_ade` of each prediction -> (N,) [m]."""
    _check_pairs(preds, gts)
    return np.array([min_ade(p, g, k) for p, g in zip(preds, gts)], dtype=float)


def min_fde_batch(preds: Sequence[GMMPrediction], gts: Sequence, k: int = 5) -> np.ndarray:
    """:func:`min_fde` of each prediction -> (N,) [m]."""
    _check_pairs(preds, gts)
    return np.array([min_fde(p, g, k) for p, g in zip(preds, gts)], dtype=float)


def nll_batch(
    preds: Sequence[GMMPrediction], gts: Sequence, clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR
) -> np.ndarray:
    """:func:`nll` of each prediction -> (N,) [nats]."""
    _check_pairs(preds, gts)
    return np.array([nll(p, g, clamp) for p, g in zip(preds, gts)], dtype=float)


def entropy_batch(preds: Sequence[GMMPrediction], weighted: bool = True) -> np.ndarray:
    """:func:`entropy` of each prediction -> (N,) [nats]."""
    return np.array([entropy(p, weighted) for p in preds], dtype=float)


def summarise(values) -> tuple[float, float]:
    """(mean, standard error of the mean) of ``values`` (any shape, flattened).

    Standard error = sample standard deviation (ddof=1) / sqrt(n); NaN when n == 1.
    Non-finite values propagate (they signal a bug upstream rather than being dropped).
    """
    v = np.ravel(np.asarray(values, dtype=float))
    if v.size == 0:
        raise ValueError("summarise needs at least one value")
    se = float(np.std(v, ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
    return float(np.mean(v)), se


def evaluate_predictions(
    preds: Sequence[GMMPrediction],
    gts: Sequence,
    k: int = 5,
    clamp: Optional[float] = NLL_LOG_DENSITY_FLOOR,
    samples: int = 1000,
    seed: int = 0,
) -> dict[str, object]:
    """All Table II metrics of a set of predictions.

    Returns ``{'minADE_k': (mean, se), 'minFDE_k': (mean, se), 'NLL': (mean, se),
    'Entropy': (mean, se), 'ECE': float, 'count': N}`` (k substituted), means and standard
    errors over predictions (one per agent and step).
    """
    _check_pairs(preds, gts)
    return {
        f"minADE_{k}": summarise(min_ade_batch(preds, gts, k)),
        f"minFDE_{k}": summarise(min_fde_batch(preds, gts, k)),
        "NLL": summarise(nll_batch(preds, gts, clamp)),
        "Entropy": summarise(entropy_batch(preds)),
        "ECE": ece(preds, gts, samples=samples, seed=seed),
        "count": len(preds),
    }
