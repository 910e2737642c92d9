"""``sumo-uasmpc calibrate``: fit a predictor's per-step covariance factors and store them.

:func:`calibrate_predictor` forecasts the validation samples exactly as the predictor hands
them to the planner (its mode rule, no calibration), fits one factor per future step
(``calibration.fit_step_scales``) and stores the :class:`~sumo_uasmpc.prediction.calibration.Calibration`
record: in the learned checkpoint's ``calibration`` entry (the default checkpoint of the
horizon, or the one given), or for constant velocity in its calibration file under the
horizon's name ('short' | 'long'; the other horizon's record is kept).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.files import write_bytes
from sumo_uasmpc.metrics.prediction import ece_from_levels
from sumo_uasmpc.prediction.calibration import (
    Calibration,
    MixtureArrays,
    fit_step_scales,
    mixture_levels,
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
) -> tuple[Calibration, Path]:
    """Fit predictor ``name`` ('constant_velocity' | 'trajectron' | 'haicu') on the validation
    samples ``val`` and store the result; returns (the record, where it was written).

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
    scales, info = fit_step_scales(mix, gts, objective, samples, seed, progress)
    ones = np.ones(mix.steps)
    report_seed = seed + 7919  # report on other draws than the fit's
    before = ece_from_levels(mixture_levels(mix, gts, ones, REPORT_SAMPLES, report_seed))[0]
    after = ece_from_levels(mixture_levels(mix, gts, scales, REPORT_SAMPLES, report_seed))[0]
    metrics = {"ECE_before": before, "ECE_after": after,
               "NLL_before": float(step_nll(mix, gts, ones).mean()), "NLL_after": float(step_nll(mix, gts, scales).mean()),
               "objective_by_step_before": info["before"], "objective_by_step_after": info["after"],
               "count": len(val)}
    cal = Calibration(tuple(float(s) for s in scales), horizon.steps, horizon.dt, objective, rule,
                      PAPER_SIGMA2 if name == "constant_velocity" else None,
                      {"data": data, "split": "val", "samples": len(val), "draws": samples, "seed": seed},
                      metrics)
    if name == "constant_velocity":
        _write_cv(target, hname, cal)
    else:
        from sumo_uasmpc.prediction.training import update_checkpoint

        update_checkpoint(target, calibration=cal.to_dict())
    return cal, target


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
