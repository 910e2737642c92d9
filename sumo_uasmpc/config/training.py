"""Validated YAML training configs for ``sumo-uasmpc train CONFIG`` (``configs/train/*.yaml``).

A training config is YAML data with exactly these top-level keys (unknown keys anywhere are
rejected, like ``sumo_uasmpc.config``: every problem is one ``ConfigError`` naming the file
and the dotted field)::

    predictor: haicu          # trajectron | haicu (the ModelConfig.use_class_probs flag)
    horizon: short            # short (10 x 0.3 s) | long (10 x 0.8 s): which shards to read
    data: data/predict        # dataset folder (manifest.json + shards/), `sumo-uasmpc dataset`
    out: sumo_uasmpc/prediction/checkpoints/haicu_short.pt
    max_train_samples: 80000  # random subset (seeded) of the train split; null = all
    max_val_samples: 6000     # random subset of the val split; null = all
    threads: 1                # torch.set_num_threads
    model: {...}              # ModelConfig overrides (widths, latent_k, covariance and control-noise floors, dropout)
    train: {...}              # TrainConfig fields (batch_size, lr, KL schedule and free bits,
                              #  mutual information, logit clip, max_iterations, eval_every,
                              #  patience, min_delta: the early-stopping rule; seed; ema_decay:
                              #  0 = off, or validate and keep a weight average; log_p_max:
                              #  the loss's clamp of a step's log-likelihood, Trajectron++'s 6;
                              #  init: a checkpoint to fine-tune, '' = random initial weights)

Relative ``data``, ``out`` and ``train.init`` paths resolve against the current working directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional

from pydantic import Field, ValidationError, field_validator

from sumo_uasmpc.config import ConfigError
from sumo_uasmpc.config.run import set_dotted
from sumo_uasmpc.config.base import Strict, first_problem
from sumo_uasmpc.config.run import SEED_MAX
from sumo_uasmpc.config.yamlfile import read_mapping

__all__ = ["ModelSection", "TrainFileConfig", "TrainSection", "load_train_config"]

#: Bounds where a value could exhaust the machine (every number is also finite).
ITERATIONS_MAX = 10_000_000
BATCH_MAX = 65_536
SAMPLES_MAX = 100_000_000
#: [s] longest training budget: 30 days.
BUDGET_MAX = 30 * 86_400.0


class ModelSection(Strict):
    """Architecture overrides (``cvae.ModelConfig``; the shapes, dt and class input come from
    the data and the predictor)."""

    latent_k: int = Field(default=25, ge=1, le=64)
    node_hidden: int = Field(default=32, ge=4, le=512)
    edge_hidden: int = Field(default=32, ge=4, le=512)
    future_hidden: int = Field(default=32, ge=4, le=512)
    p_hidden: int = Field(default=32, ge=4, le=512)
    dec_hidden: int = Field(default=32, ge=4, le=512)
    dec_input: int = Field(default=16, ge=1, le=512)
    cov_floor: float = Field(default=5e-4, gt=0, le=100, description="[m^2]")
    # lt: the smallest sigma bound of dynamics.CLASS_LIMITS (trucks' and buses' yaw rate), repeated
    # here so that this module need not import torch; ModelConfig checks it against the limits too
    control_sigma_min: float = Field(default=1e-3, gt=0, lt=0.25,
                                     description="[rad/s, m/s^2, m/s] smallest control noise (below every class bound)")
    rnn_dropout: float = Field(default=0.25, ge=0, lt=1)
    mlp_dropout: float = Field(default=0.1, ge=0, lt=1)


class TrainSection(Strict):
    """Optimisation and stopping settings (``training.TrainConfig``)."""

    batch_size: int = Field(default=256, ge=1, le=BATCH_MAX)
    lr: float = Field(default=3e-3, gt=0, le=10)
    lr_decay: float = Field(default=0.9999, gt=0, le=1)
    min_lr: float = Field(default=1e-5, gt=0, le=10)
    grad_clip: float = Field(default=1.0, ge=0)
    kl_start: float = Field(default=0.0, ge=0)
    kl_max: float = Field(default=100.0, ge=0)
    kl_crossover: float = 400.0
    kl_divisor: float = Field(default=100.0, gt=0)
    kl_min: float = Field(default=0.07, ge=0)
    mi_weight: float = Field(default=1.0, ge=0)
    clip_start: float = Field(default=0.05, gt=0)
    clip_final: float = Field(default=5.0, gt=0)
    clip_crossover: float = 300.0
    clip_divisor: float = Field(default=60.0, gt=0)
    max_iterations: int = Field(default=60000, ge=1, le=ITERATIONS_MAX)
    eval_every: int = Field(default=500, ge=1, le=ITERATIONS_MAX)
    patience: int = Field(default=8, ge=1, le=ITERATIONS_MAX)
    min_delta: float = Field(default=0.005, ge=0, description="[nats]")
    seed: int = Field(default=0, ge=0, le=SEED_MAX)
    max_seconds: float = Field(default=0.0, ge=0, le=BUDGET_MAX,
                               description="[s] safety cap on wall time, 0 = none")
    ema_decay: float = Field(default=0.0, ge=0, lt=1,
                             description="0 = off, else in [0.9, 1): validate and keep a weight average")
    log_p_max: float = Field(default=6.0, gt=0, le=100,
                             description="[nats] upper clamp of a step's log-likelihood in the loss")
    init: str = Field(default="", description="'' or a checkpoint to start from (fine-tuning)")

    @field_validator("ema_decay")
    @classmethod
    def _ema_range(cls, value: float) -> float:
        if value != 0.0 and value < 0.9:
            raise ValueError("must be 0 (off) or in [0.9, 1)")
        return value


class TrainFileConfig(Strict):
    """A whole training config file (see the module docstring)."""

    predictor: Literal["trajectron", "haicu"]
    horizon: Literal["short", "long"]
    data: Path
    out: Path
    max_train_samples: Optional[int] = Field(default=None, ge=1, le=SAMPLES_MAX)
    max_val_samples: Optional[int] = Field(default=None, ge=1, le=SAMPLES_MAX)
    threads: int = Field(default=1, ge=1, le=64)
    model: ModelSection = ModelSection()
    train: TrainSection = TrainSection()


def load_train_config(path: Path, overrides: Optional[dict[str, Any]] = None) -> TrainFileConfig:
    """Read and validate a training config; ``overrides`` replace top-level keys (e.g. the
    CLI's ``--data``/``--out``; a dotted key such as ``train.seed`` replaces a nested one).
    Raises ``ConfigError(file, field, message)``."""
    source = str(path)
    path = Path(path)
    if not path.is_file():
        raise ConfigError(source, "", "training config file not found")
    data = read_mapping(path, lambda msg: ConfigError(source, "", msg))
    for key, value in (overrides or {}).items():
        if value is not None:
            set_dotted(data, key, value, source)
    try:
        return TrainFileConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, *first_problem(exc)) from None
