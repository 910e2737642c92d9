"""``sumo-uasmpc calibrate``: fit a predictor's per-step recalibration and store it.

:func:`calibrate_predictor` forecasts the validation samples exactly as the predictor hands
them to the planner (its mode rule, no calibration), fits either one covariance factor per future
step (method 'scale', the default: ``calibration.fit_step_scales``) or a level map per step
(method 'levels': ``calibration.fit_level_map`` on the log-levels of ``samples`` draws,
``calibration.mixture_log_levels``), and stores the :class:`~sumo_uasmpc.prediction.calibration.Calibration`
record (a level map's factors at chance level ``level``, the planner's p, are stored with it): in the learned checkpoint's ``calibration`` entry (the default checkpoint of the
horizon, or the one given), or for constant velocity in its calibration file under the
horizon's name ('short' | 'long'; the other horizon's record is kept). With ``speed_edges`` the
scale method fits its factors per bin of the samples' current speed as well
(``calibration.fit_binned_scales``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.files import write_bytes
from sumo_uasmpc.metrics.prediction import ece_from_levels
from sumo_uasmpc.prediction.calibration import (
    DEFAULT_CHANCE_LEVEL,
    LEVEL_KNOTS,
    LEVELS,
    SCALE,
    Calibration,
    MixtureArrays,
    fit_binned_scales,
    fit_level_map,
    fit_step_scales,
    level_map_nll,
    mixture_levels,
    mixture_log_levels,
    speed_bin,
    step_nll,
)
from sumo_uasmpc.prediction.constant_velocity import CALIBRATION_FILE, PAPER_SIGMA2
from sumo_uasmpc.prediction.evaluation import complete_futures, predictions_for, world_futures
from sumo_uasmpc.prediction.features import TrajectoryBatch
from sumo_uasmpc.types import Horizon

__all__ = ["calibrate_predictor"]

#: Draws per step of the before/after ECE reported with a fit (a different stream than the fit's).
REPORT_SAMPLES = 500


def calibrate_predictor(
    name: str,
    val: TrajectoryBatch,
    checkpoint: Optional[Path] = None,
    objective: str = "ece",
    samples: int = 200,
    seed: int = 0,
    data: str = "",
    cv_file: Optional[Path] = None,
    progress: bool = False,
    method: str = "scale",
    level: float = DEFAULT_CHANCE_LEVEL,
    knots: int = LEVEL_KNOTS,
    speed_edges: Sequence[float] = (),
) -> tuple[Calibration, Path]:
    """Fit predictor ``name`` ('constant_velocity' | 'trajectron' | 'haicu') on the validation
    samples ``val`` and store the result; returns (the record, where it was written). method:
    'levels' | 'scale' (``objective`` is the scale method's); level: the chance level the
    stored factors of a level map are derived at; knots: of a level map; speed_edges [m/s]:
    scale method, per-step factors per bin of the samples' current speed
    (``calibration.fit_binned_scales``; the reported "after" figures apply them).

    ValueError (naming the file) for an unreadable checkpoint or calibration file."""
    from sumo_uasmpc.prediction.learned import LearnedPredictor, horizon_name

    val = complete_futures(val)
    if len(val) == 0:
        raise ValueError("calibrate: no validation sample with a complete future")
    horizon = Horizon(val.future_dt, val.future_steps)
    hname = horizon_name(horizon)
    if name == "constant_velocity":
        rule, target = {}, Path(cv_file or CALIBRATION_FILE)
    else:
        predictor = LearnedPredictor(checkpoint, name=name, horizon=horizon)  # fits what it hands the planner
        rule, target = predictor.mode_rule.to_dict(), predictor.checkpoint_for(horizon).path
    preds, _ = predictions_for(name, val, {name: checkpoint} if checkpoint else {}, calibrated=False)
    gts = world_futures(val)
    mix = MixtureArrays.from_predictions(preds)
    ones = np.ones(mix.steps)
    report_seed = seed + 7919  # report on other draws than the fit's
    report_levels = mixture_levels(mix, gts, ones, REPORT_SAMPLES, report_seed)
    sigma2 = PAPER_SIGMA2 if name == "constant_velocity" else None
    fitted_on = {"data": data, "split": "val", "samples": len(val), "draws": samples, "seed": seed}
    if method == "levels":
        knots_q = fit_level_map(mixture_log_levels(mix, gts, samples, seed), knots)
        probe = Calibration(ones, horizon.steps, horizon.dt, "ece", rule, method=LEVELS, log_levels=knots_q,
                            level=level)
        scales = probe.scales_at(level)
        report_log = mixture_log_levels(mix, gts, REPORT_SAMPLES, report_seed)
        after_levels = probe.map_levels(report_log)
        nll_after = float(level_map_nll(mix, gts, probe, report_log).mean())
        by_step = {"before": [ece_from_levels(report_levels[:, t])[0] for t in range(mix.steps)],
                   "after": [ece_from_levels(after_levels[:, t])[0] for t in range(mix.steps)]}
        extra = {"method": LEVELS, "log_levels": knots_q, "level": level}
        objective = "ece"
    elif method == "scale":
        scales, by_step = fit_step_scales(mix, gts, objective, samples, seed, progress)
        extra = {"method": SCALE}
        if speed_edges:
            rows, counts = fit_binned_scales(mix, gts, val.current_speeds, speed_edges, objective, samples, seed,
                                             pooled=scales, progress=progress)
            extra.update(speed_edges=tuple(speed_edges), bin_scales=tuple(map(tuple, rows)))
            fitted_on["bin_samples"] = counts
            after_levels, nll = _per_bin(mix, gts, speed_bin(val.current_speeds, speed_edges), rows,
                                         REPORT_SAMPLES, report_seed)
            by_step["after"] = [ece_from_levels(after_levels[:, t])[0] for t in range(mix.steps)]
            nll_after = float(nll.mean())
        else:
            after_levels = mixture_levels(mix, gts, scales, REPORT_SAMPLES, report_seed)
            nll_after = float(step_nll(mix, gts, scales).mean())
    else:
        raise ValueError(f"calibrate: method must be 'levels' or 'scale', got {method!r}")
    metrics = {"ECE_before": ece_from_levels(report_levels)[0], "ECE_after": ece_from_levels(after_levels)[0],
               "NLL_before": float(step_nll(mix, gts, ones).mean()), "NLL_after": nll_after,
               "objective_by_step_before": by_step["before"], "objective_by_step_after": by_step["after"],
               "count": len(val)}
    cal = Calibration(tuple(float(s) for s in scales), horizon.steps, horizon.dt, objective, rule, sigma2,
                      fitted_on, metrics, **extra)
    if name == "constant_velocity":
        _write_cv(target, hname, cal)
    else:
        from sumo_uasmpc.prediction.training import update_checkpoint

        update_checkpoint(target, calibration=cal.to_dict())
    return cal, target


def _per_bin(mix: MixtureArrays, gts: np.ndarray, bins: np.ndarray, rows: np.ndarray, samples: int, seed: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """(levels (N, T), NLL (N, T)) with the covariances of the samples in bin b (``bins`` (N,))
    times ``rows[b]`` (T,)."""
    levels = np.zeros(gts.shape[:2])
    nll = np.zeros(gts.shape[:2])
    for b, row in enumerate(rows):
        idx = np.flatnonzero(bins == b)
        if len(idx):
            levels[idx] = mixture_levels(mix.select(idx), gts[idx], row, samples, seed)
            nll[idx] = step_nll(mix.select(idx), gts[idx], row)
    return levels, nll


def _write_cv(path: Path, hname: str, cal: Calibration) -> None:
    records = {}
    if path.is_file():
        try:
            records = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable calibration file ({exc})") from None
        if not isinstance(records, dict):
            raise ValueError(f"{path}: not a constant-velocity calibration file")
    records[hname] = cal.to_dict()
    write_bytes(path, (json.dumps(records, indent=1, sort_keys=True) + "\n").encode())
