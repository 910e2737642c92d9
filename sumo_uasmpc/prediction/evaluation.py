"""The Table II analogue: prediction metrics of several predictors on a held-out split.

:func:`evaluate_predictors` forecasts every evaluated sample of a ``TrajectoryBatch`` with each
predictor (``constant_velocity``: the paper's baseline from the sample's current finite-
difference velocity, sigma2 = 0.02 m^2; ``trajectron`` / ``haicu``: a checkpoint through
``learned.gmm_predictions``), all in the world frame, and computes the metrics of
``metrics.prediction.evaluate_predictions`` (minADE_5, minFDE_5, NLL, entropy as mean ± s.e.
over samples; ECE over all points) plus the calibration curve and the NLL per true class.
Only samples whose whole future is known are evaluated (the metrics need (T, 2) ground truth).
:func:`write_report` writes ``table.md``, ``table.csv``, ``metrics.json`` and
``calibration.png`` (matplotlib, Agg backend).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.metrics.prediction import (
    ece_from_levels,
    entropy_batch,
    hdr_levels,
    min_ade_batch,
    min_fde_batch,
    nll_batch,
    summarise,
)
from sumo_uasmpc.prediction.constant_velocity import PAPER_SIGMA2
from sumo_uasmpc.prediction.features import TrajectoryBatch
from sumo_uasmpc.types import CLASSES, GMMPrediction

__all__ = ["CHI2_95", "METRIC_COLUMNS", "complete_futures", "constant_velocity_predictions", "ellipse_and_fde",
           "evaluate_predictors", "keep_out_area", "predictions_for",
           "write_report"]

log = logging.getLogger(__name__)

#: Table columns: (metrics key, header, has a standard error).
METRIC_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("minADE_5", "minADE_5 [m]", True), ("minFDE_5", "minFDE_5 [m]", True), ("NLL", "NLL [nats]", True),
    ("Entropy", "Entropy [nats]", True), ("ECE", "ECE", False),
)


def complete_futures(batch: TrajectoryBatch, max_samples: Optional[int] = None, seed: int = 0) -> TrajectoryBatch:
    """The samples of ``batch`` whose every future step is valid, at most ``max_samples`` of
    them (a seeded random subset, in the original order)."""
    idx = np.flatnonzero(batch.future_valid.all(1))
    if max_samples is not None and len(idx) > max_samples:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_samples, replace=False))
    return batch.select(idx)


def world_futures(batch: TrajectoryBatch) -> np.ndarray:
    """Ground-truth future positions (B, T, 2) [m] of ``batch`` in the world frame."""
    c, s = np.cos(batch.heading)[:, None], np.sin(batch.heading)[:, None]
    f = batch.future.astype(np.float64)
    x = c * f[..., 0] - s * f[..., 1] + batch.origin[:, None, 0]
    y = s * f[..., 0] + c * f[..., 1] + batch.origin[:, None, 1]
    return np.stack([x, y], -1)


def constant_velocity_predictions(batch: TrajectoryBatch, sigma2: float = PAPER_SIGMA2) -> tuple[GMMPrediction, ...]:
    """The constant-velocity baseline on dataset samples: one mode, means ``origin + v k dt``
    (v = the current finite-difference velocity of the node history, rotated to the world),
    covariance ``sigma2 I`` [m^2] at every step (as ``ConstantVelocityPredictor``)."""
    c, s = np.cos(batch.heading), np.sin(batch.heading)
    v = batch.node_hist[:, -1, 2:4].astype(np.float64)  # agent frame [m/s]
    vw = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], -1)
    t = batch.future_dt * np.arange(1, batch.future_steps + 1)
    means = batch.origin[:, None, :] + vw[:, None, :] * t[None, :, None]  # (B, T, 2)
    cov = np.broadcast_to(sigma2 * np.eye(2), (1, batch.future_steps, 2, 2))
    return tuple(GMMPrediction(f"sample{i}", np.ones(1), means[i][None], cov, batch.future_dt)
                 for i in range(len(batch)))


def _predictor(name: str, checkpoints: Mapping[str, Path], batch: TrajectoryBatch, mode_rule, calibrated: bool):
    from sumo_uasmpc.prediction.learned import LearnedPredictor
    from sumo_uasmpc.types import Horizon

    if name not in ("trajectron", "haicu"):
        raise ValueError(f"unknown predictor {name!r}; choose from constant_velocity, trajectron, haicu")
    kwargs = {} if mode_rule is None else {"mode_rule": mode_rule}
    return LearnedPredictor(checkpoints.get(name), name=name, calibration="fitted" if calibrated else "none",
                            horizon=Horizon(batch.future_dt, batch.future_steps), **kwargs)


def predictions_for(name: str, batch: TrajectoryBatch, checkpoints: Mapping[str, Path] | None = None,
                    calibrated: bool = False, mode_rule=None, cv_calibration: Optional[Path] = None,
                    ) -> tuple[tuple[GMMPrediction, ...], Optional[np.ndarray]]:
    """The forecasts predictor ``name`` hands the planner for every sample of ``batch`` (world
    frame) and the per-step covariance factors applied (None when not ``calibrated``): its mode
    rule (``mode_rule`` overrides it; ``ModeRule()`` = every mode) and, with ``calibrated``,
    its fitted factors (ValueError naming the file if it has none). Constant velocity:
    :func:`constant_velocity_predictions`, calibration from ``cv_calibration`` (default the
    shipped file)."""
    from sumo_uasmpc.prediction.calibration import scale_prediction
    from sumo_uasmpc.types import Horizon

    horizon = Horizon(batch.future_dt, batch.future_steps)
    if name == "constant_velocity":
        preds = constant_velocity_predictions(batch)
        if not calibrated:
            return preds, None
        from sumo_uasmpc.prediction.constant_velocity import CALIBRATION_FILE, ConstantVelocityPredictor

        cv = ConstantVelocityPredictor(PAPER_SIGMA2, "fitted", cv_calibration or CALIBRATION_FILE)
        factors = cv.factors_for(horizon, batch.current_speeds)  # (B, T): by each sample's speed bin
        return tuple(scale_prediction(p, f) for p, f in zip(preds, factors)), cv.scales_for(horizon)
    predictor = _predictor(name, checkpoints or {}, batch, mode_rule, calibrated)
    return predictor.predict_batch(batch), predictor.scales_for(horizon)


def calibration_record(name: str, batch: TrajectoryBatch, checkpoints: Mapping[str, Path] | None = None,
                       mode_rule=None, cv_calibration: Optional[Path] = None):
    """The fitted ``Calibration`` predictor ``name`` applies at the batch's horizon (ValueError
    naming the file if it has none)."""
    from sumo_uasmpc.types import Horizon

    horizon = Horizon(batch.future_dt, batch.future_steps)
    if name == "constant_velocity":
        from sumo_uasmpc.prediction.constant_velocity import CALIBRATION_FILE, ConstantVelocityPredictor

        return ConstantVelocityPredictor(PAPER_SIGMA2, "fitted", cv_calibration or CALIBRATION_FILE).calibration_record(horizon)
    return _predictor(name, checkpoints or {}, batch, mode_rule, True).calibration_record(horizon)


def _level_map_metrics(res: dict, raw: Sequence[GMMPrediction], gts: Sequence[np.ndarray], cal,
                       ece_samples: int, seed: int) -> dict:
    """``res`` (the metrics of the planner's forecasts, covariances times ``cal.scales_at(p)``)
    with ECE, its curve and per-step values and NLL of the level-map calibrated distribution:
    levels g_t(l) and log-density log p + log g_t'(l) of the raw forecasts ``raw``."""
    from sumo_uasmpc.prediction.calibration import MixtureArrays, level_map_nll, mixture_log_levels

    mix, gt = MixtureArrays.from_predictions(raw), np.stack(gts)
    log_levels = mixture_log_levels(mix, gt, ece_samples, seed)
    levels = cal.map_levels(log_levels)
    ece, tau, y = ece_from_levels(levels)
    return {**res, "ECE": ece, "calibration": (tau.tolist(), y.tolist()),
            "ECE_by_step": [ece_from_levels(levels[:, t])[0] for t in range(levels.shape[1])],
            "NLL": summarise(level_map_nll(mix, gt, cal, log_levels).mean(1)), "method": cal.method}


#: chi2.ppf(0.95, df=2) = -2 ln(0.05): the squared Mahalanobis radius of a 95 % ellipse.
CHI2_95: float = -2.0 * math.log(0.05)


def ellipse_and_fde(preds: Sequence[GMMPrediction], gts: Sequence[np.ndarray],
                    moving: Optional[np.ndarray] = None) -> dict[str, float]:
    """Size of the most likely mode's 95 % ellipse at the last step against the final errors:
    medians over forecasts of its semi-major axis [m], of the final displacement of the most
    likely mode's mean [m] and of the best of the top-5 means (minFDE_5) [m], and the ratios
    semi-major / FDE; with ``moving`` (N,) bool the same over the moving agents only (keys
    ending in ``_moving``: most agents of a junction wait, which makes every median ~0)."""
    major, fde_ml = [], []
    for p, g in zip(preds, gts):
        top = int(np.argmax(p.weights))
        lam = np.linalg.eigvalsh(p.covs[top, -1])[-1]
        major.append(math.sqrt(CHI2_95 * lam))
        fde_ml.append(float(np.linalg.norm(p.means[top, -1] - g[-1])))
    major, fde_ml = np.array(major), np.array(fde_ml)
    fde_best = min_fde_batch(preds, gts, 5)
    out: dict[str, float] = {}
    for suffix, rows in (("", np.ones(len(major), bool)), ("_moving", moving)):
        if rows is None or not np.any(rows):
            continue
        m, f1, f5 = float(np.median(major[rows])), float(np.median(fde_ml[rows])), float(np.median(fde_best[rows]))
        out.update({f"semi_major_95_median{suffix}": m, f"fde_most_likely_median{suffix}": f1,
                    f"fde_best_of_5_median{suffix}": f5, f"ratio_to_most_likely{suffix}": m / max(f1, 1e-9),
                    f"ratio_to_best_of_5{suffix}": m / max(f5, 1e-9), f"count{suffix}": int(np.sum(rows))})
    return out


#: Current speed [m/s] from which an agent counts as moving in :func:`ellipse_and_fde`.
MOVING_SPEED: float = 1.0


def keep_out_area(preds: Sequence[GMMPrediction], gts: Optional[Sequence[np.ndarray]] = None,
                  step: int = -1) -> dict[str, float]:
    """What the planner must keep out of: per forecast the sum over its modes of the 95 % ellipse
    areas pi chi2_95 sqrt(det Sigma) [m^2] at one step (default the last; every mode is a
    keep-out region at the same level, however light), median and mean over forecasts; with
    ``gts``, ``coverage``: the share of ground-truth points (every step) inside at least one of
    their forecast's 95 % ellipses."""
    area = np.array([float(np.sum(math.pi * CHI2_95 * np.sqrt(np.linalg.det(p.covs[:, step])))) for p in preds])
    out = {"median": float(np.median(area)), "mean": float(area.mean())}
    if gts is not None:
        inside = []
        for p, g in zip(preds, gts):
            d = g[None] - p.means  # (K, T, 2)
            a, b, c = p.covs[..., 0, 0], p.covs[..., 0, 1], p.covs[..., 1, 1]
            d2 = (c * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / (a * c - b * b)
            inside.append((d2 <= CHI2_95).any(0))
        out["coverage"] = float(np.mean(inside))
    return out


def ece_by_alpha(preds: Sequence[GMMPrediction], gts: Sequence[np.ndarray], alphas: Sequence[float],
                 samples: int = 1000, seed: int = 0) -> dict[float, float]:
    """ECE of the forecasts with every covariance multiplied by alpha (the planner's
    Sigma -> alpha Sigma), one value per alpha: ground-truth HDR levels from
    ``calibration.mixture_levels`` (exact for one-mode forecasts, else ``samples`` draws per
    step with ``default_rng(seed)``, the same draws for every alpha) and ``ece_from_levels``.
    The alpha whose ECE is lowest is the one that makes the forecasts calibrated."""
    from sumo_uasmpc.prediction.calibration import MixtureArrays, mixture_levels

    mix = MixtureArrays.from_predictions(preds)
    gt = np.stack([np.asarray(g, dtype=float) for g in gts])  # (N, T, 2)
    return {float(a): float(ece_from_levels(mixture_levels(mix, gt, np.full(mix.steps, float(a)), samples, seed))[0])
            for a in alphas}


def evaluate_predictors(
    names: Sequence[str],
    batch: TrajectoryBatch,
    checkpoints: Optional[Mapping[str, Path]] = None,
    ece_samples: int = 1000,
    seed: int = 0,
    progress: bool = True,
    calibrated: bool = False,
    all_modes: bool = False,
    cv_calibration: Optional[Path] = None,
    mode_rules: Sequence = (),
    alphas: Sequence[float] = (),
) -> dict[str, dict]:
    """Metrics of each predictor in ``names`` on ``batch`` (only complete futures are used;
    pass the output of :func:`complete_futures`). ``checkpoints``: predictor name -> file
    (default: the committed checkpoint of the batch's horizon). Rows: every name as it hands
    forecasts to the planner (mode rule, no calibration); with ``calibrated`` also
    ``<name>+calibrated`` (its fitted factors; for a level map, ECE and NLL are those of the
    level-map calibrated distribution, the rest of the planner's forecasts at the factors of
    chance level 0.95); with ``all_modes`` also ``<name>:all_modes``
    (learned predictors with every latent mode, the model's full mixture); for every
    ``modes.ModeRule`` in ``mode_rules`` also ``<name>[<rule>]`` (learned predictors, that rule
    instead of their own, uncalibrated).

    Returns row name -> the ``metrics.prediction.evaluate_predictions`` keys (``minADE_5``,
    ``minFDE_5``, ``NLL``, ``Entropy`` as (mean, se), ``ECE``, ``count``; ECE from
    ``ece_samples`` draws per step with ``default_rng(seed)``) plus ``'calibration': (tau, y)``
    lists, ``'NLL_by_class': {class: (mean, count)}``, ``'modes'`` (mean number of modes),
    ``'ellipse'`` (:func:`ellipse_and_fde`), for calibrated rows ``'scales'``, and with
    ``alphas`` for every predictor's own row ``'ECE_by_alpha'`` (:func:`ece_by_alpha`).
    """
    from tqdm.auto import tqdm

    from sumo_uasmpc.prediction.modes import ModeRule

    batch = complete_futures(batch)
    if len(batch) == 0:
        raise ValueError("no sample with a complete future to evaluate")
    gts = list(world_futures(batch))
    rows: list[tuple[str, str, bool, object]] = []
    for name in names:
        rows.append((name, name, False, None))
        if calibrated:
            rows.append((f"{name}+calibrated", name, True, None))
        if all_modes and name != "constant_velocity":
            rows.append((f"{name}:all_modes", name, False, ModeRule()))
        if name != "constant_velocity":
            rows += [(f"{name}[{r.label()}]", name, False, r) for r in mode_rules]
    out: dict[str, dict] = {}
    raw_of: dict[tuple, tuple] = {}  # (predictor, mode rule) -> its uncalibrated forecasts
    for row, name, cal, rule in tqdm(rows, desc="evaluate", unit="row", disable=not progress):
        preds, scales = predictions_for(name, batch, checkpoints, cal, rule, cv_calibration)
        if not cal:
            raw_of[(name, rule)] = preds
        out[row] = _metrics(preds, gts, batch, ece_samples, seed)
        if cal:
            from sumo_uasmpc.prediction.calibration import LEVELS

            record = calibration_record(name, batch, checkpoints, rule, cv_calibration)
            if record.method == LEVELS:  # the raw forecasts, made once (the model is run once per row)
                raw = raw_of.get((name, rule)) or predictions_for(name, batch, checkpoints, False, rule,
                                                                   cv_calibration)[0]
                out[row] = _level_map_metrics(out[row], raw, gts, record, ece_samples, seed)
        if alphas and row == name:
            out[row]["ECE_by_alpha"] = ece_by_alpha(preds, gts, alphas, ece_samples, seed)
        if scales is not None:
            out[row]["scales"] = [float(v) for v in scales]
        log.info("%s: NLL %.3f, ECE %.3f on %d samples", row, out[row]["NLL"][0], out[row]["ECE"], len(batch))
    return out


def _metrics(preds, gts, batch: TrajectoryBatch, ece_samples: int, seed: int) -> dict:
    per = nll_batch(preds, gts)
    # the levels once, for ECE and the curve (as metrics.prediction.ece / calibration_curve)
    rng = np.random.default_rng(seed)
    levels = np.stack([hdr_levels(p, g, ece_samples, rng) for p, g in zip(preds, gts)])  # (N, T)
    ece, tau, y = ece_from_levels(levels)
    res = {"minADE_5": summarise(min_ade_batch(preds, gts, 5)), "minFDE_5": summarise(min_fde_batch(preds, gts, 5)),
           "NLL": summarise(per), "Entropy": summarise(entropy_batch(preds)), "ECE": ece, "count": len(preds),
           "calibration": (tau.tolist(), y.tolist()),
           "ECE_by_step": [ece_from_levels(levels[:, t])[0] for t in range(levels.shape[1])],
           "modes": float(np.mean([p.num_modes for p in preds])),
           "ellipse": ellipse_and_fde(preds, gts, np.linalg.norm(batch.node_hist[:, -1, 2:4], axis=-1) >= MOVING_SPEED),
           "keep_out_m2": keep_out_area(preds, gts)}
    res["NLL_by_class"] = {c: (float(per[batch.node_class == i].mean()), int((batch.node_class == i).sum()))
                           for i, c in enumerate(CLASSES) if np.any(batch.node_class == i)}
    return res


def _cell(value, with_se: bool, digits: int = 3) -> str:
    if with_se:
        m, se = value
        return f"{m:.{digits}f} ± {se:.{digits}f}" if math.isfinite(se) else f"{m:.{digits}f}"
    return f"{value:.{digits}f}"


def write_report(results: Mapping[str, dict], out: Path, title: str, extra: Optional[dict] = None) -> dict[str, Path]:
    """Write ``table.md`` (Markdown: the metrics, then the ellipse-vs-FDE check), ``table.csv``
    (mean and se columns), ``metrics.json`` (everything, calibration curves included, plus
    ``extra``) and ``calibration.png`` into ``out``. All four are made before any is written,
    and each is written atomically (``files``): a stop leaves no half-written file."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sumo_uasmpc.files import json_safe, write_bytes, write_text

    out = Path(out)
    header = ["predictor", *(h for _, h, _ in METRIC_COLUMNS), "modes", "keep-out [m²]", "coverage", "N"]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, r in results.items():
        cells = [name, *(_cell(r[k], se) for k, _, se in METRIC_COLUMNS), f"{r['modes']:.2f}",
                 f"{r['keep_out_m2']['median']:.3g}", f"{r['keep_out_m2']['coverage']:.3f}", str(r["count"])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard error over samples; ECE over all predicted points; modes: mean number of "
              "modes handed to the planner; keep-out: median over forecasts of the summed 95 % ellipse areas "
              "of its modes at the last step; coverage: share of ground-truth points inside one of their "
              "forecast's 95 % ellipses. Lower is better, except entropy (lower = more confident).", "",
              "| predictor | agents | 95 % semi-major, last step [m] | FDE most likely mode [m] | minFDE_5 [m] | "
              "ratio (most likely) | ratio (best of 5) |", "|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        e = r["ellipse"]
        for suffix, label in (("", "all"), ("_moving", f"moving (≥ {MOVING_SPEED:g} m/s)")):
            if f"semi_major_95_median{suffix}" not in e:
                continue
            lines.append(f"| {name} | {label} | {e['semi_major_95_median' + suffix]:.2f} | "
                         f"{e['fde_most_likely_median' + suffix]:.2f} | {e['fde_best_of_5_median' + suffix]:.2f} | "
                         f"{e['ratio_to_most_likely' + suffix]:.2f} | {e['ratio_to_best_of_5' + suffix]:.2f} |")
    lines += ["", "Medians over forecasts; the ellipse is the most likely mode's at the last step."]
    table = io.StringIO(newline="")
    w = csv.writer(table)
    w.writerow(["predictor", *[c for k, _, se in METRIC_COLUMNS for c in ((k, f"{k}_se") if se else (k,))], "count"])
    for name, r in results.items():
        row: list = [name]
        for k, _, se in METRIC_COLUMNS:
            row += [f"{r[k][0]:.6g}", f"{r[k][1]:.6g}"] if se else [f"{r[k]:.6g}"]
        w.writerow(row + [r["count"]])
    js_text = json.dumps(json_safe({"title": title, "results": results, **(extra or {})}), indent=1) + "\n"
    fig, ax = plt.subplots(figsize=(4.8, 4.8))
    ax.plot([0, 1], [1, 0], "k--", lw=1, label="calibrated")
    for name, r in results.items():
        tau, y = r["calibration"]
        ax.plot(tau, y, lw=1.5, ls="--" if name.endswith("+calibrated") else "-", label=f"{name} (ECE {r['ECE']:.3f})")
    ax.set_xlabel("probability level τ")
    ax.set_ylabel("fraction of ground-truth points with level ≥ τ")
    ax.set_title("\n".join(textwrap.wrap(title, 60)), fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    png_bytes = io.BytesIO()
    fig.savefig(png_bytes, dpi=120, format="png")
    plt.close(fig)
    md, csv_path, js, png = out / "table.md", out / "table.csv", out / "metrics.json", out / "calibration.png"
    write_text(md, "\n".join(lines) + "\n")
    write_text(csv_path, table.getvalue())
    write_text(js, js_text)
    write_bytes(png, png_bytes.getvalue())
    return {"markdown": md, "csv": csv_path, "json": js, "plot": png}
