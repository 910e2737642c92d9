"""The learned predictors 'trajectron' and 'haicu' (``Predictor`` adapters around ``cvae.CVAE``).

``LearnedPredictor(checkpoint, name)`` loads a checkpoint written by ``training.train`` and, per
``predict(obs, horizon)`` call, builds the agent-centric features of every agent of ``obs``
(``features.features_from_observation``), runs all agents in one forward pass, and maps the
agent-frame GMMs back to the world frame (means rotated and translated, covariances
``R Sigma R^T``). Then, in this order:

1. the mode rule (``modes.ModeRule``, default :data:`DEFAULT_MODE_RULE`) decides which of the K
   latent modes reach the planner and renormalises their weights;
2. with ``calibration='fitted'`` every covariance of future step t is multiplied by the
   checkpoint's fitted factor s_t (``calibration.Calibration``, written by
   ``sumo-uasmpc calibrate``), so the planner's ``alpha`` stays "a scale on top of what the
   predictor says".

The predictor is stateful: it keeps each agent's perceived class probabilities and the ego's
positions of the last ~2.5 s (``features.ObservationBuffer``) because an ``Observation``
carries only the current class vector and no ego history, while the model reads 2 s of both.
Call it at every simulation step (or accept that unrecorded steps repeat the nearest recorded
vector) and ``reset()`` it between episodes.

``checkpoint=None`` uses the default checkpoints ``DEFAULT_CHECKPOINT_DIR / f"{name}_{short|long}.pt"``
chosen by the requested horizon (3 s at 0.3 s or 8 s at 0.8 s), loaded on first use or, when
``horizon`` is given, at construction (so a missing, mismatched or uncalibrated checkpoint is
an error before an episode starts).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch

from sumo_uasmpc.prediction.calibration import DEFAULT_CHANCE_LEVEL, Calibration
from sumo_uasmpc.prediction.cvae import CVAE, batch_to_tensors
from sumo_uasmpc.prediction.features import ObservationBuffer, TrajectoryBatch, features_from_observation
from sumo_uasmpc.prediction.modes import ModeRule
from sumo_uasmpc.prediction.training import Checkpoint, load_checkpoint
from sumo_uasmpc.types import GMMPrediction, Horizon, Observation


__all__ = ["DEFAULT_CHECKPOINT_DIR", "DEFAULT_MODE_RULE", "VARIANTS", "LearnedPredictor", "default_checkpoint",
           "gmm_arrays", "gmm_predictions"]

log = logging.getLogger(__name__)

#: Where the committed default checkpoints live.
DEFAULT_CHECKPOINT_DIR: Path = Path(__file__).resolve().parent / "checkpoints"
#: Predictor name -> the model's class input (``ModelConfig.class_input``).
VARIANTS: dict[str, str] = {"trajectron": "argmax", "haicu": "probs"}
#: Which modes reach the planner by default (see docs/learned_predictors.md, "Low-weight modes").
DEFAULT_MODE_RULE: ModeRule = ModeRule(mass=1.0, max_modes=3, min_weight=0.05)

CalibrationMode = Literal["none", "fitted"]


def default_checkpoint(name: str, horizon: Horizon) -> Path:
    """The default checkpoint path of predictor ``name`` for the paper's short or long horizon."""
    return DEFAULT_CHECKPOINT_DIR / f"{name}_{horizon_name(horizon)}.pt"


def horizon_name(horizon: Horizon) -> str:
    """'short' | 'long' for the paper's horizons; ValueError for any other."""
    for hname in ("short", "long"):
        h = Horizon.named(hname)
        if h.steps == horizon.steps and math.isclose(h.dt, horizon.dt, abs_tol=1e-9):
            return hname
    raise ValueError(
        f"no default checkpoint for a horizon of {horizon.steps} steps at {horizon.dt} s "
        "(defaults exist for 10 x 0.3 s and 10 x 0.8 s); pass checkpoint="
    )


class LearnedPredictor:
    """A trained CVAE as a ``Predictor`` (see the module docstring).

    checkpoint: a checkpoint file (loaded now: a missing or mismatched file raises here,
    naming it) or None for the per-horizon defaults; name: 'trajectron' (argmax class) or
    'haicu' (class probabilities); the checkpoint must be of that variant; mode_rule: which
    modes reach the planner; calibration: 'none' or 'fitted' (the checkpoint's per-step
    covariance factors, by each agent's speed bin if it has bins; ValueError naming the file
    if it has none, or if they were fitted under another mode rule); horizon: load and check the checkpoint for it now; chance_level:
    the planner's p, at which a level-map calibration's factors are derived
    (``Calibration.scales_at``).
    """

    def __init__(self, checkpoint: Optional[Path] = None, name: str = "trajectron", device: str = "cpu",
                 mode_rule: ModeRule = DEFAULT_MODE_RULE, calibration: CalibrationMode = "none",
                 horizon: Optional[Horizon] = None, chance_level: float = DEFAULT_CHANCE_LEVEL) -> None:
        if name not in VARIANTS:
            raise ValueError(f"LearnedPredictor.name must be one of {sorted(VARIANTS)}, got {name!r}")
        if calibration not in ("none", "fitted"):
            raise ValueError(f"LearnedPredictor.calibration must be 'none' or 'fitted', got {calibration!r}")
        self.name = name
        self.device = device
        self.mode_rule = mode_rule
        self.calibration = calibration
        self.chance_level = float(chance_level)
        self._fixed: Optional[Checkpoint] = None
        self._defaults: dict[Path, Checkpoint] = {}
        self._cal: dict[Path, Optional[Calibration]] = {}  # the applied calibration per checkpoint
        self._buffer = ObservationBuffer()
        if checkpoint is not None:
            self._fixed = self._load(Path(checkpoint))
        if horizon is not None:
            self.checkpoint_for(horizon)

    def _load(self, path: Path) -> Checkpoint:
        ck = load_checkpoint(path, self.device)
        if ck.model_config.class_input != VARIANTS[self.name]:
            other = {v: k for k, v in VARIANTS.items()}.get(ck.model_config.class_input, ck.model_config.class_input)
            raise ValueError(f"{path}: is a {other}-style checkpoint, not {self.name}")
        self._cal[ck.path] = self._record(ck) if self.calibration == "fitted" else None
        log.info("loaded %s checkpoint %s (horizon %d x %.2f s)", self.name, path,
                 ck.model_config.future_steps, ck.model_config.future_dt)
        return ck

    def _record(self, ck: Checkpoint) -> Calibration:
        if not ck.calibration:
            raise ValueError(f"{ck.path}: has no fitted calibration; run `sumo-uasmpc calibrate` on it "
                             "or use predictor.calibration: none")
        cal = Calibration.from_dict(ck.calibration, str(ck.path))
        mc = ck.model_config
        if not cal.matches(mc.future_steps, mc.future_dt):
            raise ValueError(f"{ck.path}: its calibration is for {cal.steps} x {cal.dt} s, the model for "
                             f"{mc.future_steps} x {mc.future_dt} s")
        if ModeRule.from_dict(cal.mode_rule) != self.mode_rule:
            raise ValueError(f"{ck.path}: its calibration was fitted with mode rule {cal.mode_rule}, this predictor "
                             f"uses {self.mode_rule.to_dict()}; fit it again with that rule")
        return cal

    def checkpoint_for(self, horizon: Horizon) -> Checkpoint:
        """The checkpoint used for ``horizon``; ValueError if its horizon differs."""
        if self._fixed is not None:
            ck = self._fixed
        else:
            path = default_checkpoint(self.name, horizon)
            if path not in self._defaults:
                self._defaults[path] = self._load(path)
            ck = self._defaults[path]
        mc = ck.model_config
        if mc.future_steps != horizon.steps or not math.isclose(mc.future_dt, horizon.dt, abs_tol=1e-9):
            raise ValueError(
                f"{ck.path}: the model predicts {mc.future_steps} steps at {mc.future_dt} s but the "
                f"requested horizon is {horizon.steps} steps at {horizon.dt} s; use a checkpoint "
                "trained for this horizon"
            )
        return ck

    def scales_for(self, horizon: Horizon) -> Optional[np.ndarray]:
        """The per-step covariance factors applied at ``horizon`` (None without calibration;
        with speed bins, the pooled fit: each agent gets its bin's, :meth:`Calibration.factors`)."""
        cal = self._cal[self.checkpoint_for(horizon).path]
        return None if cal is None else cal.scales_at(self.chance_level)

    def _factors(self, cal: Optional[Calibration], batch: TrajectoryBatch) -> Optional[np.ndarray]:
        """Covariance factors under ``cal``: (B, T) by the samples' speed bins, (T,) for every
        sample without bins (None: no calibration)."""
        if cal is None:
            return None
        if not cal.speed_edges:
            return cal.scales_at(self.chance_level)
        return cal.factors(batch.current_speeds, self.chance_level)

    def calibration_record(self, horizon: Horizon) -> Calibration:
        """The fitted calibration of the checkpoint used at ``horizon`` (ValueError naming the
        file if it has none or it does not fit)."""
        return self._record(self.checkpoint_for(horizon))

    def reset(self) -> None:
        """Forget the buffered class probabilities and ego positions (new episode)."""
        self._buffer.reset()

    def predict(self, obs: Observation, horizon: Horizon) -> tuple[GMMPrediction, ...]:
        """One ``GMMPrediction`` per ``obs.agents`` (same order), world frame, with
        ``horizon.steps`` steps ``horizon.dt`` apart, after the mode rule and the calibration.
        All agents go through one forward pass."""
        ck = self.checkpoint_for(horizon)
        self._buffer.update(obs)
        if not obs.agents:
            return ()
        batch = features_from_observation(obs, self._buffer, ck.feature_config, horizon.dt, horizon.steps)
        return gmm_predictions(ck.model, batch, [ag.agent_id for ag in obs.agents], self.device,
                               mode_rule=self.mode_rule, scales=self._factors(self._cal[ck.path], batch))

    def predict_batch(self, batch: TrajectoryBatch, agent_ids: Optional[Sequence[str]] = None,
                      mode_rule: Optional[ModeRule] = None, calibrated: Optional[bool] = None,
                      ) -> tuple[GMMPrediction, ...]:
        """World-frame forecasts of the samples of a dataset batch (for evaluation), one per
        sample, as :meth:`predict` makes them; ``mode_rule`` / ``calibrated`` override the
        predictor's own; ``agent_ids`` default to ``'sample<i>'``."""
        ck = self.checkpoint_for(Horizon(batch.future_dt, batch.future_steps))
        ck.model_config.check_batch(batch)
        ids = [f"sample{i}" for i in range(len(batch))] if agent_ids is None else list(agent_ids)
        use = self.calibration == "fitted" if calibrated is None else calibrated
        cal = (self._cal[ck.path] or self._record(ck)) if use else None
        return gmm_predictions(ck.model, batch, ids, self.device, mode_rule=mode_rule or self.mode_rule,
                               scales=self._factors(cal, batch))


def _to_world(means: np.ndarray, covs: np.ndarray, heading: np.ndarray, origin: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Agent-frame means (B, K, T, 2) and covariances (B, K, T, 2, 2) to the world: rotated by
    heading (B,) [rad] and shifted by origin (B, 2) [m]; covariances R S R^T written out
    elementwise (exactly symmetric; a 3-operand einsum was a third of the inference time)."""
    c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]
    mx, my = means[..., 0], means[..., 1]
    out_m = np.stack([c * mx - s * my + origin[:, None, None, 0], s * mx + c * my + origin[:, None, None, 1]], -1)
    a, b, d = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    cc, ss, cs = c * c, s * s, c * s
    xx = cc * a - 2.0 * cs * b + ss * d
    yy = ss * a + 2.0 * cs * b + cc * d
    xy = cs * (a - d) + (cc - ss) * b
    out_c = np.stack([np.stack([xx, xy], -1), np.stack([xy, yy], -1)], -2)
    return out_m, out_c


def gmm_arrays(model: CVAE, batch: TrajectoryBatch, device: str = "cpu", chunk: int = 1024,
               top: Optional[int] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run ``model`` on ``batch`` in chunks: weights (B, K) of every mode (renormalised), the
    indices (B, M) of the decoded modes (``top``: the M most probable, in order of decreasing
    weight, ties by index; None: all K in index order), and their world-frame means
    (B, M, T, 2) [m] and covariances (B, M, T, 2, 2) [m^2], float64."""
    k = model.cfg.latent_k

    def select(w: torch.Tensor) -> np.ndarray:
        if top is None or top >= k:
            return np.broadcast_to(np.arange(k), w.shape).copy()
        return np.argsort(-w.double().numpy(), axis=-1, kind="stable")[:, :top]

    ws, idxs, ms, cs = [], [], [], []
    for start in range(0, len(batch), chunk):
        part = batch if len(batch) <= chunk else batch.select(slice(start, start + chunk))
        w, idx, means, covs = model.predict_modes(batch_to_tensors(part, device), select)
        w = w.double().cpu().numpy()
        m, c = _to_world(means, covs, part.heading, part.origin)
        ws.append(w / w.sum(-1, keepdims=True))
        idxs.append(idx.cpu().numpy())
        ms.append(m)
        cs.append(c)
    return np.concatenate(ws), np.concatenate(idxs), np.concatenate(ms), np.concatenate(cs)


def gmm_predictions(
    model: CVAE, batch: TrajectoryBatch, agent_ids: Sequence[str], device: str = "cpu", chunk: int = 1024,
    mode_rule: ModeRule = ModeRule(), scales: Optional[np.ndarray] = None,
) -> tuple[GMMPrediction, ...]:
    """One world-frame ``GMMPrediction`` per sample of ``batch`` (:func:`gmm_arrays`), with
    ``mode_rule`` applied (default: every mode, in index order; otherwise the kept modes in
    order of decreasing weight, only those decoded) and step t's covariances times ``scales[t]``
    ((T,), the same for every sample) or ``scales[b, t]`` ((B, T), per sample)."""
    if len(agent_ids) != len(batch):
        raise ValueError(f"{len(agent_ids)} agent ids for {len(batch)} samples")
    if len(batch) == 0:
        return ()
    w, idx, means, covs = gmm_arrays(model, batch, device, chunk, None if mode_rule.keeps_all else mode_rule.max_modes)
    if scales is not None:
        s = np.asarray(scales, dtype=float)
        covs = covs * (s[None, None, :, None, None] if s.ndim == 1 else s[:, None, :, None, None])
    if mode_rule.keeps_all:
        return GMMPrediction.batch(agent_ids, w, means, covs, batch.future_dt)
    keep = np.take_along_axis(mode_rule.mask(w), idx, -1)  # (B, M): the kept ones among the decoded
    # the decoded modes are in order of decreasing weight, so the kept ones are too
    return GMMPrediction.batch(agent_ids, np.take_along_axis(w, idx, -1), means, covs, batch.future_dt, keep)
