"""The learned predictors 'trajectron' and 'haicu' (``Predictor`` adapters around ``cvae.CVAE``).

``LearnedPredictor(checkpoint, name)`` loads a checkpoint written by ``training.train`` and, per
``predict(obs, horizon)`` call, builds the agent-centric features of every agent of ``obs``
(``features.features_from_observation``), runs all agents in one forward pass, and maps the
agent-frame GMMs back to the world frame (means rotated and translated, covariances
``R Sigma R^T``). One ``GMMPrediction`` per agent, K modes (the latent values) with weights
p(z | x).

The predictor is stateful: it keeps each agent's perceived class probabilities and the ego's
positions of the last ~2.5 s (``features.ObservationBuffer``) because an ``Observation``
carries only the current class vector and no ego history, while the model reads 2 s of both. Call it at every simulation
step (or accept that unrecorded steps repeat the nearest recorded vector) and ``reset()`` it
between episodes.

``checkpoint=None`` uses the default checkpoints ``DEFAULT_CHECKPOINT_DIR / f"{name}_{short|long}.pt"``
chosen by the requested horizon (3 s at 0.3 s or 8 s at 0.8 s) and loaded on first use.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.prediction.cvae import CVAE, batch_to_tensors
from sumo_uasmpc.prediction.features import ObservationBuffer, TrajectoryBatch, features_from_observation
from sumo_uasmpc.prediction.training import Checkpoint, load_checkpoint
from sumo_uasmpc.types import GMMPrediction, Horizon, Observation

__all__ = ["DEFAULT_CHECKPOINT_DIR", "VARIANTS", "LearnedPredictor", "default_checkpoint", "gmm_predictions"]

log = logging.getLogger(__name__)

#: Where the committed default checkpoints live.
DEFAULT_CHECKPOINT_DIR: Path = Path(__file__).resolve().parent / "checkpoints"
#: Predictor name -> whether its model reads class probabilities.
VARIANTS: dict[str, bool] = {"trajectron": False, "haicu": True}


def default_checkpoint(name: str, horizon: Horizon) -> Path:
    """The default checkpoint path of predictor ``name`` for the paper's short or long horizon."""
    for hname in ("short", "long"):
        h = Horizon.named(hname)
        if h.steps == horizon.steps and math.isclose(h.dt, horizon.dt, abs_tol=1e-9):
            return DEFAULT_CHECKPOINT_DIR / f"{name}_{hname}.pt"
    raise ValueError(
        f"no default {name} checkpoint for a horizon of {horizon.steps} steps at {horizon.dt} s "
        "(defaults exist for 10 x 0.3 s and 10 x 0.8 s); pass checkpoint="
    )


class LearnedPredictor:
    """A trained CVAE as a ``Predictor`` (see the module docstring).

    checkpoint: a checkpoint file (loaded now: a missing or mismatched file raises here,
    naming it) or None for the per-horizon defaults; name: 'trajectron' (state histories only)
    or 'haicu' (plus class probabilities); the checkpoint must be of that variant.
    """

    def __init__(self, checkpoint: Optional[Path] = None, name: str = "trajectron", device: str = "cpu") -> None:
        if name not in VARIANTS:
            raise ValueError(f"LearnedPredictor.name must be one of {sorted(VARIANTS)}, got {name!r}")
        self.name = name
        self.device = device
        self._fixed: Optional[Checkpoint] = None
        self._defaults: dict[Path, Checkpoint] = {}
        self._buffer = ObservationBuffer()
        if checkpoint is not None:
            self._fixed = self._load(Path(checkpoint))

    def _load(self, path: Path) -> Checkpoint:
        ck = load_checkpoint(path, self.device)
        if ck.model_config.use_class_probs != VARIANTS[self.name]:
            other = "haicu" if ck.model_config.use_class_probs else "trajectron"
            raise ValueError(f"{path}: is a {other}-style checkpoint, not {self.name}")
        log.info("loaded %s checkpoint %s (horizon %d x %.2f s)", self.name, path,
                 ck.model_config.future_steps, ck.model_config.future_dt)
        return ck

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

    def reset(self) -> None:
        """Forget the buffered class probabilities and ego positions (new episode)."""
        self._buffer.reset()

    def predict(self, obs: Observation, horizon: Horizon) -> tuple[GMMPrediction, ...]:
        """One K-mode ``GMMPrediction`` per ``obs.agents`` (same order), world frame, with
        ``horizon.steps`` steps ``horizon.dt`` apart. All agents go through one forward pass."""
        ck = self.checkpoint_for(horizon)
        self._buffer.update(obs)
        if not obs.agents:
            return ()
        batch = features_from_observation(obs, self._buffer, ck.feature_config, horizon.dt, horizon.steps)
        return gmm_predictions(ck.model, batch, [ag.agent_id for ag in obs.agents], self.device)

    def predict_batch(self, batch: TrajectoryBatch, agent_ids: Optional[Sequence[str]] = None) -> tuple[GMMPrediction, ...]:
        """World-frame forecasts of the samples of a dataset batch (for evaluation), one per
        sample; ``agent_ids`` default to ``'sample<i>'``. The batch must match the horizon."""
        ck = self.checkpoint_for(Horizon(batch.future_dt, batch.future_steps))
        ck.model_config.check_batch(batch)
        ids = [f"sample{i}" for i in range(len(batch))] if agent_ids is None else list(agent_ids)
        return gmm_predictions(ck.model, batch, ids, self.device)


def gmm_predictions(
    model: CVAE, batch: TrajectoryBatch, agent_ids: Sequence[str], device: str = "cpu", chunk: int = 1024
) -> tuple[GMMPrediction, ...]:
    """Run ``model`` on ``batch`` (in chunks of ``chunk`` samples) and return one world-frame
    ``GMMPrediction`` per sample: means rotated by the frame heading and shifted by its origin,
    covariances ``R Sigma R^T`` (re-symmetrised), weights renormalised in float64."""
    if len(agent_ids) != len(batch):
        raise ValueError(f"{len(agent_ids)} agent ids for {len(batch)} samples")
    out: list[GMMPrediction] = []
    for start in range(0, len(batch), chunk):
        part = batch.select(slice(start, start + chunk))
        w, means, covs = model.predict(batch_to_tensors(part, device))
        w = w.double().cpu().numpy()
        means = means.double().cpu().numpy()  # (B, K, T, 2) agent frames
        covs = covs.double().cpu().numpy()
        c, s = np.cos(part.heading), np.sin(part.heading)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (B, 2, 2) frame -> world
        means_w = np.einsum("bij,bktj->bkti", rot, means) + part.origin[:, None, None, :]
        covs_w = np.einsum("bij,bktjl,bml->bktim", rot, covs, rot)
        covs_w = 0.5 * (covs_w + np.swapaxes(covs_w, -1, -2))
        w = w / w.sum(-1, keepdims=True)
        out += [GMMPrediction(agent_ids[start + i], w[i], means_w[i], covs_w[i], part.future_dt)
                for i in range(len(part))]
    return tuple(out)
