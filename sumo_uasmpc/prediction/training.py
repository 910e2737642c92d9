"""Training of the CVAE predictors, and checkpoints.

``train(config, train_data, val_data, out_path)`` optimises the ELBO of ``cvae.CVAE`` with Adam,
KL annealing (Trajectron++'s sigmoid schedule over iterations), gradient clipping and an
exponential learning-rate decay; it evaluates the validation NLL (the ``metrics.prediction.nll``
definition, under p(z | x)) after every epoch and keeps the best epoch's checkpoint at
``out_path``. Seeded: the same config and data give the same weights on the same machine.

A checkpoint (``torch.save`` of plain data, loaded with ``weights_only=True``) holds:
``format_version``, ``schema_hash`` (of the ``ModelConfig``/``FeatureConfig`` field names and
types and the format version), ``model_config``, ``feature_config``, ``train_config``,
``val_metrics`` and ``state_dict``. :func:`load_checkpoint` raises ``FileNotFoundError`` or
``ValueError`` naming the file when it is missing, corrupted or written by incompatible code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sumo_uasmpc.prediction.cvae import CVAE, ModelConfig, batch_to_tensors
from sumo_uasmpc.prediction.features import FeatureConfig, TrajectoryBatch

__all__ = ["FORMAT_VERSION", "Checkpoint", "TrainConfig", "evaluate", "kl_weight", "load_checkpoint",
           "save_checkpoint", "schema_hash", "train"]

log = logging.getLogger(__name__)

#: Checkpoint layout version; bump when the stored structure changes.
FORMAT_VERSION: int = 1


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``model`` fixes the architecture (its future_steps/dt must match the
    data); epochs; batch_size; lr (Adam) with ``lr_decay`` per iteration; grad_clip (norm);
    KL weight schedule ``kl_start + (kl_max - kl_start) * sigmoid((it - kl_crossover) /
    kl_divisor)`` over iterations ``it``; mi_weight: weight of the mutual-information bonus
    (0 = off); seed; feature: the feature config the data was built with (stored for inference);
    max_seconds [s]: wall-time budget of the optimisation (0 = none): when it is spent the
    current epoch stops early, is validated like any other, and training ends.
    """

    model: ModelConfig
    epochs: int = 20
    batch_size: int = 64
    lr: float = 3e-3
    lr_decay: float = 0.9999
    grad_clip: float = 1.0
    kl_start: float = 0.0
    kl_max: float = 1.0
    kl_crossover: float = 400.0
    kl_divisor: float = 40.0
    mi_weight: float = 0.0
    seed: int = 0
    feature: FeatureConfig = field(default_factory=FeatureConfig)
    max_seconds: float = 0.0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0 or not self.kl_divisor > 0:
            raise ValueError("TrainConfig: epochs, batch_size, lr and kl_divisor must be positive")
        if not self.max_seconds >= 0:
            raise ValueError(f"TrainConfig.max_seconds must be >= 0, got {self.max_seconds}")


def kl_weight(cfg: TrainConfig, iteration: int) -> float:
    """The annealed KL weight at ``iteration`` (Trajectron++'s sigmoid schedule)."""
    s = 1.0 / (1.0 + math.exp(-(iteration - cfg.kl_crossover) / cfg.kl_divisor))
    return cfg.kl_start + (cfg.kl_max - cfg.kl_start) * s


def _type_name(tp: Any) -> str:
    return tp if isinstance(tp, str) else getattr(tp, "__name__", repr(tp))


def schema_hash() -> str:
    """Hash of the hyperparameter schema (field names and types) and ``FORMAT_VERSION``."""
    parts = [f"v{FORMAT_VERSION}"]
    for cls in (ModelConfig, FeatureConfig):
        parts += [f"{cls.__name__}.{f.name}:{_type_name(f.type)}" for f in dataclasses.fields(cls)]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, gradients off) and what it was trained with."""

    path: Path
    model: CVAE
    model_config: ModelConfig
    feature_config: FeatureConfig
    train_config: dict
    val_metrics: dict


def save_checkpoint(path: Path, model: CVAE, cfg: TrainConfig, val_metrics: dict) -> None:
    """Write a checkpoint atomically (temporary file, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format_version": FORMAT_VERSION,
        "schema_hash": schema_hash(),
        "model_config": dataclasses.asdict(model.cfg),
        "feature_config": dataclasses.asdict(cfg.feature),
        "train_config": dataclasses.asdict(cfg),
        "val_metrics": dict(val_metrics),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device: str = "cpu") -> Checkpoint:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Raises ``FileNotFoundError`` if ``path`` does not exist, ``ValueError`` naming the file if it
    is not a readable checkpoint, has another format version or schema hash, or its weights do
    not fit the model its config describes.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"predictor checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise ValueError(f"{path}: not a readable predictor checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or "format_version" not in data:
        raise ValueError(f"{path}: not a sumo-uasmpc predictor checkpoint")
    if data["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {data['format_version']} does not match this code's "
            f"{FORMAT_VERSION}; retrain the model"
        )
    if data.get("schema_hash") != schema_hash():
        raise ValueError(
            f"{path}: checkpoint was written for model schema {data.get('schema_hash')}, this code "
            f"expects {schema_hash()}; retrain the model or use the code version it was trained with"
        )
    try:
        mcfg = ModelConfig(**data["model_config"])
        fcfg = FeatureConfig(**data["feature_config"])
        model = CVAE(mcfg).to(device)
        model.load_state_dict(data["state_dict"], strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: checkpoint does not match the model code ({exc})") from None
    model.eval().requires_grad_(False)  # an inference model; re-enable gradients to fine-tune
    return Checkpoint(path, model, mcfg, fcfg, data.get("train_config", {}), data.get("val_metrics", {}))


@torch.no_grad()
def evaluate(model: CVAE, data: TrajectoryBatch, kl: float = 1.0, batch_size: int = 512) -> dict[str, float]:
    """Validation metrics of ``model`` on ``data``: ``nll`` (mean over samples with a valid
    future step of the per-sample p(z|x) mixture NLL, clamped per step at -20), ``nll_se`` (its
    standard error), ``loss`` (the ELBO loss at KL weight ``kl``), ``count``."""
    was_training = model.training
    model.eval()
    nlls, losses, weights = [], [], []
    for start in range(0, len(data), batch_size):
        part = data.select(slice(start, start + batch_size))
        loss, terms = model.losses(batch_to_tensors(part), kl)
        nlls.append(terms["nll"][terms["nll_valid"]].numpy())
        losses.append(float(loss) * len(part))
        weights.append(len(part))
    model.train(was_training)
    v = np.concatenate(nlls) if nlls else np.zeros(0)
    n = max(sum(weights), 1)
    return {
        "nll": float(v.mean()) if v.size else math.nan,
        "nll_se": float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan,
        "loss": sum(losses) / n,
        "count": int(v.size),
    }


def train(
    config: TrainConfig,
    train_data: TrajectoryBatch,
    val_data: TrajectoryBatch,
    out_path: Path,
    progress: bool = True,
) -> dict:
    """Train a CVAE and keep the best checkpoint (lowest validation NLL) at ``out_path``.

    Returns ``{'checkpoint', 'best_epoch', 'best_val', 'history', 'initial_val', 'train_seconds',
    'parameters'}``: ``history`` is one dict per epoch (``epoch``, ``train_loss``, ``kl_weight``,
    ``val_nll``, ``val_loss``), ``initial_val`` the validation metrics before training;
    ``stopped_early`` is True when ``config.max_seconds`` ended training before ``epochs``.
    """
    from tqdm.auto import tqdm

    config.model.check_batch(train_data)
    config.model.check_batch(val_data)
    if len(train_data) == 0 or len(val_data) == 0:
        raise ValueError("train: training and validation data must not be empty")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = CVAE(config.model)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=config.lr_decay)
    n_params = sum(p.numel() for p in model.parameters())
    initial = evaluate(model, val_data, config.kl_max)
    log.info("training %s-style CVAE (%d parameters) on %d samples, validating on %d; initial val NLL %.3f",
             "haicu" if config.model.use_class_probs else "trajectron", n_params, len(train_data),
             len(val_data), initial["nll"])
    history, best, best_epoch, it, out_of_time = [], math.inf, -1, 0, False
    t0 = time.perf_counter()
    n_batches = math.ceil(len(train_data) / config.batch_size)
    bar = tqdm(total=config.epochs * n_batches, disable=not progress, desc="train", unit="it")
    try:
        for epoch in range(config.epochs):
            model.train()
            order = rng.permutation(len(train_data))
            total, count = 0.0, 0
            for start in range(0, len(order), config.batch_size):
                idx = order[start : start + config.batch_size]
                beta = kl_weight(config, it)
                loss, _ = model.losses(batch_to_tensors(train_data.select(idx)), beta, config.mi_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
                count += len(idx)
                it += 1
                bar.update(1)
                if config.max_seconds > 0 and time.perf_counter() - t0 > config.max_seconds:
                    out_of_time = True
                    break
            val = evaluate(model, val_data, config.kl_max)
            row = {"epoch": epoch, "train_loss": total / count, "kl_weight": beta,
                   "val_nll": val["nll"], "val_loss": val["loss"]}
            history.append(row)
            bar.set_postfix(val_nll=f"{val['nll']:.3f}")
            log.info("epoch %d: train loss %.3f, val NLL %.3f", epoch, row["train_loss"], val["nll"])
            if val["nll"] < best:
                best, best_epoch = val["nll"], epoch
                save_checkpoint(out_path, model, config, {**val, "epoch": epoch})
            if out_of_time:
                log.info("time budget of %.0f s spent after epoch %d", config.max_seconds, epoch)
                break
    finally:
        bar.close()
    if best_epoch < 0:  # every epoch gave NaN: still leave a checkpoint to inspect
        save_checkpoint(out_path, model, config, {**val, "epoch": config.epochs - 1})
    return {
        "checkpoint": str(out_path), "best_epoch": best_epoch, "best_val": best, "history": history,
        "initial_val": initial, "train_seconds": time.perf_counter() - t0, "parameters": n_params,
        "stopped_early": out_of_time,
    }

