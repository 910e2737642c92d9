"""Training of the CVAE predictors to convergence, and checkpoints.

``train(config, train_data, val_data, out_path)`` optimises the Trajectron++ loss of
``cvae.CVAE`` with Adam, an exponential learning-rate decay per iteration (floored at
``min_lr``), gradient-norm clipping, the sigmoid KL-weight schedule and the annealed latent
logit clip of Trajectron++. Every ``eval_every`` iterations it measures the validation NLL (the
``metrics.prediction.nll`` definition, under p(z | x)) and keeps the best model at
``out_path``; it stops when the NLL has not improved by ``min_delta`` for ``patience``
evaluations in a row (early stopping), or at ``max_iterations``. The rule is the same for every
variant, so the two predictors get the same budget whatever the machine's speed. Seeded: the
same config and data give the same weights on the same machine.

The training data are turned into tensors once; each iteration gathers a random batch by
index (an epoch is one random permutation), so the per-iteration cost is the model's.

A checkpoint (``torch.save`` of plain data, loaded with ``weights_only=True``) holds:
``format_version``, ``schema_hash`` (of the ``ModelConfig``/``FeatureConfig`` field names and
types and the format version), ``model_config``, ``feature_config``, ``train_config``,
``val_metrics``, ``state_dict`` and, once fitted, ``calibration`` (``prediction.calibration``).
:func:`load_checkpoint` raises ``FileNotFoundError`` or ``ValueError`` naming the file when it is
missing, corrupted or written by incompatible code. A schema in ``LEGACY_SCHEMAS`` (an older
one whose added fields have known values, e.g. ``control_sigma_min`` = 0.01 before it existed)
loads with those values filled in.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from sumo_uasmpc.files import atomic_write
from sumo_uasmpc.prediction.cvae import CVAE, LOG_P_MAX, ModelConfig, batch_to_tensors
from sumo_uasmpc.prediction.dynamics import LEGACY_SIGMA_MIN
from sumo_uasmpc.prediction.features import FeatureConfig, TrajectoryBatch

__all__ = ["FINE_TUNE_FIELDS", "FORMAT_VERSION", "LEGACY_SCHEMAS", "Checkpoint", "TrainConfig", "ema_update", "evaluate", "kl_weight", "load_checkpoint",
           "initial_weights", "logit_clip", "read_checkpoint_data", "save_checkpoint", "schema_hash", "set_cov_floor", "train",
           "update_checkpoint"]

log = logging.getLogger(__name__)

#: Checkpoint layout version; bump when the stored structure changes.
FORMAT_VERSION: int = 2


@dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    model: the architecture (its future_steps/dt must match the data); batch_size; lr (Adam)
    with ``lr_decay`` per iteration down to ``min_lr``; grad_clip (norm, 0 = off);
    KL weight ``kl_start + (kl_max - kl_start) sigmoid((it - kl_crossover) / kl_divisor)``
    over iterations ``it`` and free bits ``kl_min`` [nats] (Trajectron++: 0 -> 100, crossover
    400, 100 iterations per unit of the sigmoid, 0.07); mi_weight: weight of I_p(x; z)
    (Trajectron++: 1); latent logit clip ``clip_start -> clip_final`` by the same sigmoid
    (``clip_crossover``, ``clip_divisor``); max_iterations; eval_every [iterations] between
    validations; patience [validations] without an improvement of at least ``min_delta``
    [nats] before stopping; max_val_batches: validation batch size; seed; feature: the feature
    config the data was built with (stored for inference); max_seconds [s]: a safety cap on
    the wall time (0 = none; the stopping rule is ``patience``, not this); ema_decay: 0 (off)
    or the decay d in [0.9, 1) of an exponential moving average of the weights, updated after
    every step as ``ema = d' ema + (1 - d') w`` with ``d' = min(d, (1 + it) / (10 + it))`` (the
    usual warm-up, so early iterates do not linger); validation, early stopping and the saved
    checkpoint then use the averaged weights (``ema_update``); log_p_max [nats]: the upper
    clamp of each step's log-likelihood in the loss (``cvae.LOG_P_MAX``, Trajectron++'s 6);
    init: '' (random initial weights) or a checkpoint whose weights training starts from
    (fine-tuning: its model must equal ``model`` in every field but the covariance floor and
    the dropout rates, which do not shape the weights; ``initial_weights``).
    """

    model: ModelConfig
    batch_size: int = 256
    lr: float = 3e-3
    lr_decay: float = 0.9999
    min_lr: float = 1e-5
    grad_clip: float = 1.0
    kl_start: float = 0.0
    kl_max: float = 100.0
    kl_crossover: float = 400.0
    kl_divisor: float = 100.0
    kl_min: float = 0.07
    mi_weight: float = 1.0
    clip_start: float = 0.05
    clip_final: float = 5.0
    clip_crossover: float = 300.0
    clip_divisor: float = 60.0
    max_iterations: int = 60_000
    eval_every: int = 500
    patience: int = 8
    min_delta: float = 0.005
    seed: int = 0
    feature: FeatureConfig = field(default_factory=FeatureConfig)
    max_seconds: float = 0.0
    ema_decay: float = 0.0
    log_p_max: float = LOG_P_MAX
    init: str = ""

    def __post_init__(self) -> None:
        if self.batch_size < 1 or not self.lr > 0 or not self.kl_divisor > 0 or not self.clip_divisor > 0:
            raise ValueError("TrainConfig: batch_size, lr, kl_divisor and clip_divisor must be positive")
        if self.max_iterations < 1 or self.eval_every < 1 or self.patience < 1 or self.min_delta < 0:
            raise ValueError("TrainConfig: max_iterations, eval_every, patience must be >= 1, min_delta >= 0")
        if not self.max_seconds >= 0:
            raise ValueError(f"TrainConfig.max_seconds must be >= 0, got {self.max_seconds}")
        if not (self.ema_decay == 0.0 or 0.9 <= self.ema_decay < 1.0):
            raise ValueError(f"TrainConfig.ema_decay must be 0 (off) or in [0.9, 1), got {self.ema_decay}")
        if not math.isfinite(self.log_p_max):
            raise ValueError(f"TrainConfig.log_p_max must be finite, got {self.log_p_max}")


def _sigmoid_schedule(start: float, final: float, crossover: float, divisor: float, iteration: int) -> float:
    return start + (final - start) / (1.0 + math.exp(-(iteration - crossover) / divisor))


def kl_weight(cfg: TrainConfig, iteration: int) -> float:
    """The annealed KL weight at ``iteration`` (Trajectron++'s sigmoid schedule)."""
    return _sigmoid_schedule(cfg.kl_start, cfg.kl_max, cfg.kl_crossover, cfg.kl_divisor, iteration)


def logit_clip(cfg: TrainConfig, iteration: int) -> float:
    """The annealed bound of the latent logits at ``iteration`` (Trajectron++)."""
    return _sigmoid_schedule(cfg.clip_start, cfg.clip_final, cfg.clip_crossover, cfg.clip_divisor, iteration)


def _type_name(tp: Any) -> str:
    return tp if isinstance(tp, str) else getattr(tp, "__name__", repr(tp))


#: Schemas of older checkpoints that load with the fields added since filled in with the values
#: they were trained with: schema hash -> {ModelConfig field: value}.
LEGACY_SCHEMAS: dict[str, dict[str, Any]] = {
    "3de4211dfdba65ec": {"control_sigma_min": LEGACY_SIGMA_MIN},  # before control_sigma_min
}


def schema_hash() -> str:
    """Hash of the hyperparameter schema (field names and types) and ``FORMAT_VERSION``."""
    parts = [f"v{FORMAT_VERSION}"]
    for cls in (ModelConfig, FeatureConfig):
        parts += [f"{cls.__name__}.{f.name}:{_type_name(f.type)}" for f in dataclasses.fields(cls)]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, gradients off), what it was trained with and
    its fitted calibration record (None when ``calibrate`` has not been run on it)."""

    path: Path
    model: CVAE
    model_config: ModelConfig
    feature_config: FeatureConfig
    train_config: dict
    val_metrics: dict
    calibration: Optional[dict] = None


def _torch_save(path: Path, payload: dict) -> None:
    atomic_write(Path(path), lambda tmp: torch.save(payload, tmp))


def save_checkpoint(path: Path, model: CVAE, cfg: TrainConfig, val_metrics: dict) -> None:
    """Write a checkpoint atomically (``sumo_uasmpc.files.atomic_write``)."""
    payload = {
        "format_version": FORMAT_VERSION,
        "schema_hash": schema_hash(),
        "model_config": dataclasses.asdict(model.cfg),
        "feature_config": dataclasses.asdict(cfg.feature),
        "train_config": dataclasses.asdict(cfg),
        "val_metrics": dict(val_metrics),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
    }
    _torch_save(path, payload)


def read_checkpoint_data(path: Path) -> dict:
    """The raw payload of a checkpoint file (ValueError naming the file if unreadable)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"predictor checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types (with long messages) for a damaged file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"{path}: not a readable predictor checkpoint ({type(exc).__name__}: {first})") from None
    if not isinstance(data, dict) or "format_version" not in data:
        raise ValueError(f"{path}: not a sumo-uasmpc predictor checkpoint")
    return data


def update_checkpoint(path: Path, **records: Any) -> None:
    """Add or replace plain-data records (e.g. ``training=``, ``calibration=``) of a checkpoint,
    atomically. Values must be JSON-like (they are loaded with ``weights_only=True``)."""
    import json

    data = read_checkpoint_data(path)
    for key, value in records.items():
        data[key] = json.loads(json.dumps(value))
    _torch_save(path, data)


def load_checkpoint(path: Path, device: str = "cpu") -> Checkpoint:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Raises ``FileNotFoundError`` if ``path`` does not exist, ``ValueError`` naming the file if it
    is not a readable checkpoint, has another format version or schema hash, or its weights do
    not fit the model its config describes.
    """
    path = Path(path)
    data = read_checkpoint_data(path)
    if data["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {data['format_version']} does not match this code's "
            f"{FORMAT_VERSION}; retrain the model"
        )
    legacy = LEGACY_SCHEMAS.get(data.get("schema_hash"))
    if legacy is not None:
        data["model_config"] = {**legacy, **data.get("model_config", {})}
    elif data.get("schema_hash") != schema_hash():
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
    return Checkpoint(path, model, mcfg, fcfg, data.get("train_config", {}), data.get("val_metrics", {}),
                      data.get("calibration"))


@torch.no_grad()
def ema_update(average: CVAE, model: CVAE, decay: float, iteration: int) -> float:
    """One step of the weight average (``TrainConfig.ema_decay``): every parameter of
    ``average`` becomes ``d' average + (1 - d') model`` with ``d' = min(decay, (1 + iteration) /
    (10 + iteration))``; buffers are copied. Returns d'. Why: the validation NLL of the raw
    weights jumps 0.1-0.3 nats between validations late in training (the learning rate is still
    6-9e-4 there), so early stopping and the kept checkpoint picked noise; the average does not
    jump."""
    d = min(decay, (1.0 + iteration) / (10.0 + iteration))
    for p_avg, p in zip(average.parameters(), model.parameters()):
        p_avg.lerp_(p.detach(), 1.0 - d)  # d p_avg + (1 - d) p
    for b_avg, b in zip(average.buffers(), model.buffers()):
        b_avg.copy_(b)
    return d


def _select(tensors: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v.index_select(0, idx) for k, v in tensors.items()}


@torch.no_grad()
def evaluate(model: CVAE, data: TrajectoryBatch | dict[str, torch.Tensor], kl: float = 1.0,
             batch_size: int = 1024, log_p_max: float = LOG_P_MAX) -> dict[str, float]:
    """Validation metrics of ``model`` on ``data`` (a batch or its tensors): ``nll`` (mean over
    samples with a valid future step of the per-sample p(z|x) mixture NLL, clamped per step at
    -20), ``nll_se`` (its standard error), ``loss`` (the training loss at KL weight ``kl``,
    without the logit clip), ``count``."""
    tensors = batch_to_tensors(data) if isinstance(data, TrajectoryBatch) else data
    n = len(tensors["node_hist"])
    was_training = model.training
    model.eval()
    nlls, losses, weights = [], [], []
    for start in range(0, n, batch_size):
        part = {k: v[start:start + batch_size] for k, v in tensors.items()}
        loss, terms = model.losses(part, kl, log_p_max=log_p_max)
        nlls.append(terms["nll"][terms["nll_valid"]].numpy())
        losses.append(float(loss) * len(part["node_hist"]))
        weights.append(len(part["node_hist"]))
    model.train(was_training)
    v = np.concatenate(nlls) if nlls else np.zeros(0)
    total = max(sum(weights), 1)
    return {
        "nll": float(v.mean()) if v.size else math.nan,
        "nll_se": float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan,
        "loss": sum(losses) / total,
        "count": int(v.size),
    }


#: ModelConfig fields a fine-tuning may change: they do not shape the weights.
FINE_TUNE_FIELDS: frozenset[str] = frozenset({"cov_floor", "control_sigma_min", "rnn_dropout", "mlp_dropout"})


def initial_weights(path: Path, model: ModelConfig) -> dict[str, torch.Tensor]:
    """The weights of checkpoint ``path`` to start a training of ``model`` from (fine-tuning).
    ValueError naming the file if it is not a loadable checkpoint or its model differs from
    ``model`` in a field outside ``FINE_TUNE_FIELDS`` (e.g. the other variant's class input)."""
    ck = load_checkpoint(path)
    theirs, ours = dataclasses.asdict(ck.model_config), dataclasses.asdict(model)
    differ = sorted(k for k in ours if k not in FINE_TUNE_FIELDS and theirs.get(k) != ours[k])
    if differ:
        raise ValueError(f"{path}: cannot start this training from it: its model differs in "
                         + ", ".join(f"{k} ({theirs.get(k)!r}, not {ours[k]!r})" for k in differ))
    return {k: v.detach().clone() for k, v in ck.model.state_dict().items()}


def train(
    config: TrainConfig,
    train_data: TrajectoryBatch,
    val_data: TrajectoryBatch,
    out_path: Path,
    progress: bool = True,
) -> dict:
    """Train a CVAE until early stopping and keep the best checkpoint (lowest validation NLL)
    at ``out_path``.

    Returns ``{'checkpoint', 'best_iteration', 'best_val', 'history', 'initial_val',
    'train_seconds', 'iterations', 'samples_per_second', 'parameters', 'stopped_by'}``:
    ``history`` holds one dict per validation (``iteration``, ``epoch``, ``train_loss`` (mean
    since the previous validation), ``kl_weight``, ``val_nll``, ``val_loss``, ``seconds``);
    ``stopped_by`` is 'patience', 'max_iterations' or 'max_seconds'.
    """
    from tqdm.auto import tqdm

    config.model.check_batch(train_data)
    config.model.check_batch(val_data)
    if len(train_data) == 0 or len(val_data) == 0:
        raise ValueError("train: training and validation data must not be empty")
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    model = CVAE(config.model)
    if config.init:
        model.load_state_dict(initial_weights(Path(config.init), config.model))
    # the averaged weights validated and saved (None: the raw weights are)
    average = copy.deepcopy(model).requires_grad_(False) if config.ema_decay > 0 else None
    scored = model if average is None else average
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    floor = config.min_lr / config.lr
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: max(config.lr_decay ** it, floor))
    n_params = sum(p.numel() for p in model.parameters())
    tensors = batch_to_tensors(train_data)
    val_tensors = batch_to_tensors(val_data)
    n = len(train_data)
    initial = evaluate(model, val_tensors, config.kl_max, log_p_max=config.log_p_max)
    log.info("training %s CVAE (%d parameters) on %d samples, validating on %d; initial val NLL %.3f",
             config.model.class_input, n_params, n, len(val_data), initial["nll"])
    history: list[dict] = []
    best, best_it, stale, it, stopped_by = math.inf, -1, 0, 0, "max_iterations"
    order, pos, epoch = torch.randperm(n, generator=gen), 0, 0
    total, count = 0.0, 0
    t0 = time.perf_counter()
    opt_seconds = 0.0  # optimisation only (without validation), for samples per second
    bar = tqdm(total=config.max_iterations, disable=not progress, desc="train", unit="it")
    model.train()
    try:
        while it < config.max_iterations:
            if pos >= n:
                order, pos, epoch = torch.randperm(n, generator=gen), 0, epoch + 1
            idx = order[pos:pos + config.batch_size]
            pos += config.batch_size
            t_it = time.perf_counter()
            beta = kl_weight(config, it)
            loss, _ = model.losses(_select(tensors, idx), beta, config.mi_weight, config.kl_min,
                                   logit_clip(config, it), config.log_p_max)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            sched.step()
            if average is not None:
                ema_update(average, model, config.ema_decay, it)
            opt_seconds += time.perf_counter() - t_it
            total += float(loss.detach()) * len(idx)
            count += len(idx)
            it += 1
            bar.update(1)
            out_of_time = config.max_seconds > 0 and time.perf_counter() - t0 > config.max_seconds
            if it % config.eval_every == 0 or it == config.max_iterations or out_of_time:
                val = evaluate(scored, val_tensors, config.kl_max, log_p_max=config.log_p_max)
                row = {"iteration": it, "epoch": epoch, "train_loss": total / max(count, 1), "kl_weight": beta,
                       "val_nll": val["nll"], "val_loss": val["loss"],
                       "seconds": round(time.perf_counter() - t0, 1)}
                history.append(row)
                total, count = 0.0, 0
                bar.set_postfix(val_nll=f"{val['nll']:.3f}", best=f"{min(best, val['nll']):.3f}")
                log.info("iteration %d (epoch %d): train loss %.3f, val NLL %.3f", it, epoch, row["train_loss"],
                         val["nll"])
                if val["nll"] < best - config.min_delta:
                    stale = 0
                else:
                    stale += 1
                if val["nll"] < best:
                    best, best_it = val["nll"], it
                    save_checkpoint(out_path, scored, config, {**val, "iteration": it})
                if stale >= config.patience:
                    stopped_by = "patience"
                    break
                if out_of_time:
                    stopped_by = "max_seconds"
                    break
    finally:
        bar.close()
    if best_it < 0:  # every validation gave NaN: still leave a checkpoint to inspect
        save_checkpoint(out_path, scored, config, {**val, "iteration": it})
    return {
        "checkpoint": str(out_path), "best_iteration": best_it, "best_val": best, "history": history,
        "initial_val": initial, "train_seconds": time.perf_counter() - t0, "iterations": it,
        "epochs": it * config.batch_size / n, "samples_per_second": it * config.batch_size / max(opt_seconds, 1e-9),
        "parameters": n_params, "stopped_by": stopped_by,
    }


def set_cov_floor(path: Path, floor: float) -> float:
    """Give the checkpoint at ``path`` the covariance floor ``floor`` [m^2] (``ModelConfig.cov_floor``,
    added to every position covariance) without retraining, atomically; returns the old floor.
    Every forecast's means and weights stay the same and each covariance changes by
    ``(floor - old) I``. The fitted calibration, fitted under the old floor, is removed (run
    ``sumo-uasmpc calibrate`` again). ValueError naming the file if it is not a loadable
    checkpoint or ``floor`` is not positive; the file is then unchanged."""
    if not (isinstance(floor, (int, float)) and math.isfinite(floor) and floor > 0):
        raise ValueError(f"{path}: cov_floor must be a positive number of m^2, got {floor!r}")
    ck = load_checkpoint(path)  # the whole checkpoint checked before anything is written
    data = read_checkpoint_data(path)
    old = float(ck.model_config.cov_floor)
    data["model_config"] = dataclasses.asdict(dataclasses.replace(ck.model_config, cov_floor=float(floor)))
    data["schema_hash"] = schema_hash()  # the model config is now complete (a legacy schema's filled in)
    data.pop("calibration", None)
    data.setdefault("edits", []).append({"cov_floor": [old, float(floor)]})  # what was changed after training
    _torch_save(path, data)
    return old
