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

__all__ = ["METRIC_COLUMNS", "complete_futures", "constant_velocity_predictions", "evaluate_predictors",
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


def _predictions(name: str, batch: TrajectoryBatch, checkpoints: Mapping[str, Path]) -> tuple[GMMPrediction, ...]:
    if name == "constant_velocity":
        return constant_velocity_predictions(batch)
    if name in ("trajectron", "haicu"):
        from sumo_uasmpc.prediction.learned import LearnedPredictor

        return LearnedPredictor(checkpoints.get(name), name=name).predict_batch(batch)
    raise ValueError(f"unknown predictor {name!r}; choose from constant_velocity, trajectron, haicu")


def evaluate_predictors(
    names: Sequence[str],
    batch: TrajectoryBatch,
    checkpoints: Optional[Mapping[str, Path]] = None,
    ece_samples: int = 1000,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, dict]:
    """Metrics of each predictor in ``names`` on ``batch`` (only complete futures are used;
    pass the output of :func:`complete_futures`). ``checkpoints``: predictor name -> file
    (default: the committed checkpoint of the batch's horizon).

    Returns name -> the ``metrics.prediction.evaluate_predictions`` keys (``minADE_5``,
    ``minFDE_5``, ``NLL``, ``Entropy`` as (mean, se), ``ECE``, ``count``; the same definitions,
    ECE from ``ece_samples`` draws per step with ``default_rng(seed)``) plus ``'calibration':
    (tau, y)`` lists and ``'NLL_by_class': {class: (mean, count)}``.
    """
    from tqdm.auto import tqdm

    batch = complete_futures(batch)
    if len(batch) == 0:
        raise ValueError("no sample with a complete future to evaluate")
    gts = list(world_futures(batch))
    out: dict[str, dict] = {}
    for name in tqdm(list(names), desc="evaluate", unit="predictor", disable=not progress):
        preds = _predictions(name, batch, checkpoints or {})
        per = nll_batch(preds, gts)
        # the levels once, for ECE and the curve (as metrics.prediction.ece / calibration_curve)
        rng = np.random.default_rng(seed)
        levels = np.concatenate([hdr_levels(p, g, ece_samples, rng) for p, g in zip(preds, gts)])
        ece, tau, y = ece_from_levels(levels)
        res = {"minADE_5": summarise(min_ade_batch(preds, gts, 5)), "minFDE_5": summarise(min_fde_batch(preds, gts, 5)),
               "NLL": summarise(per), "Entropy": summarise(entropy_batch(preds)), "ECE": ece, "count": len(preds),
               "calibration": (tau.tolist(), y.tolist())}
        res["NLL_by_class"] = {c: (float(per[batch.node_class == i].mean()), int((batch.node_class == i).sum()))
                               for i, c in enumerate(CLASSES) if np.any(batch.node_class == i)}
        out[name] = res
        log.info("%s: NLL %.3f, ECE %.3f on %d samples", name, res["NLL"][0], res["ECE"], len(batch))
    return out


def _cell(value, with_se: bool, digits: int = 3) -> str:
    if with_se:
        m, se = value
        return f"{m:.{digits}f} ± {se:.{digits}f}" if math.isfinite(se) else f"{m:.{digits}f}"
    return f"{value:.{digits}f}"


def write_report(results: Mapping[str, dict], out: Path, title: str) -> dict[str, Path]:
    """Write ``table.md`` (Markdown), ``table.csv`` (mean and se columns), ``metrics.json``
    (everything, calibration curves included) and ``calibration.png`` into ``out``. All four
    are made before any is written, and each is written atomically (``files``): a stop
    leaves no half-written file."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sumo_uasmpc.files import write_bytes, write_text

    out = Path(out)
    header = ["predictor", *(h for _, h, _ in METRIC_COLUMNS), "N"]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, r in results.items():
        cells = [name, *(_cell(r[k], se) for k, _, se in METRIC_COLUMNS), str(r["count"])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard error over samples; ECE over all predicted points. Lower is better, "
              "except entropy (lower = more confident)."]
    table = io.StringIO(newline="")
    w = csv.writer(table)
    w.writerow(["predictor", *[c for k, _, se in METRIC_COLUMNS for c in ((k, f"{k}_se") if se else (k,))], "count"])
    for name, r in results.items():
        row: list = [name]
        for k, _, se in METRIC_COLUMNS:
            row += [f"{r[k][0]:.6g}", f"{r[k][1]:.6g}"] if se else [f"{r[k]:.6g}"]
        w.writerow(row + [r["count"]])
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [1, 0], "k--", lw=1, label="calibrated")
    for name, r in results.items():
        tau, y = r["calibration"]
        ax.plot(tau, y, lw=2, label=f"{name} (ECE {r['ECE']:.3f})")
    ax.set_xlabel("probability level τ")
    ax.set_ylabel("fraction of ground-truth points with level ≥ τ")
    ax.set_title("\n".join(textwrap.wrap(title, 60)), fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png_bytes = io.BytesIO()
    fig.savefig(png_bytes, dpi=120, format="png")
    plt.close(fig)
    md, csv_path, js, png = out / "table.md", out / "table.csv", out / "metrics.json", out / "calibration.png"
    write_text(md, "\n".join(lines) + "\n")
    write_text(csv_path, table.getvalue())
    write_text(js, json.dumps({"title": title, "results": results}, indent=1) + "\n")
    write_bytes(png, png_bytes.getvalue())
    return {"markdown": md, "csv": csv_path, "json": js, "plot": png}
