"""Predictors by name, so that configs name a predictor as data (never as an import path).

``PREDICTORS`` maps a name to a factory returning a ``Predictor``. Learned predictors
('trajectron', 'haicu') register themselves with ``register_predictor`` using a factory that
imports torch lazily, so importing this module stays cheap and torch-free.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Callable, Optional

from sumo_uasmpc.prediction.base import Predictor
from sumo_uasmpc.prediction.calibration import DEFAULT_CHANCE_LEVEL
from sumo_uasmpc.prediction.constant_velocity import ConstantVelocityPredictor
from sumo_uasmpc.prediction.modes import ModeRule
from sumo_uasmpc.types import Horizon


def _learned(name: str, checkpoint: Optional[Path], device: str, calibration: str, horizon: Optional[Horizon],
             mode_rule: Optional[ModeRule], chance_level: float) -> Predictor:
    from sumo_uasmpc.prediction.learned import DEFAULT_MODE_RULE, LearnedPredictor

    return LearnedPredictor(checkpoint, name=name, device=device, calibration=calibration, horizon=horizon,
                            mode_rule=DEFAULT_MODE_RULE if mode_rule is None else mode_rule, chance_level=chance_level)


def _trajectron(checkpoint: Optional[Path] = None, device: str = "cpu", calibration: str = "none",
                horizon: Optional[Horizon] = None, mode_rule: Optional[ModeRule] = None,
                chance_level: float = DEFAULT_CHANCE_LEVEL) -> Predictor:
    """Trajectron++-style CVAE (``prediction.learned``; torch is imported on first use), the
    most likely perceived class as its class input. ``checkpoint=None``: the default checkpoint
    of the requested horizon; calibration: 'none' | 'fitted'; horizon: check now; mode_rule:
    which modes reach the planner (None: ``learned.DEFAULT_MODE_RULE``); chance_level: the
    planner's p, for a level-map calibration."""
    return _learned("trajectron", checkpoint, device, calibration, horizon, mode_rule, chance_level)


def _haicu(checkpoint: Optional[Path] = None, device: str = "cpu", calibration: str = "none",
           horizon: Optional[Horizon] = None, mode_rule: Optional[ModeRule] = None,
           chance_level: float = DEFAULT_CHANCE_LEVEL) -> Predictor:
    """HAICU-style CVAE (class probabilities in the histories); arguments as ``_trajectron``."""
    return _learned("haicu", checkpoint, device, calibration, horizon, mode_rule, chance_level)


#: The shipped learned predictors: their checkpoint defaults to the one of the run's horizon.
LEARNED_PREDICTORS: tuple[str, ...] = ("trajectron", "haicu")

PREDICTORS: dict[str, Callable[..., Predictor]] = {
    "constant_velocity": ConstantVelocityPredictor,
    "trajectron": _trajectron,
    "haicu": _haicu,
}


def register_predictor(name: str, factory: Callable[..., Predictor], *, overwrite: bool = False) -> None:
    """Add ``factory`` under ``name``; re-registering a name raises unless ``overwrite``."""
    if name in PREDICTORS and not overwrite:
        raise ValueError(f"predictor {name!r} is already registered")
    PREDICTORS[name] = factory


def make_predictor(name: str, **kwargs) -> Predictor:
    """Build the predictor registered as ``name`` with ``kwargs``.

    Raises ``ValueError`` naming the known predictors for an unknown name, and naming the
    accepted arguments for arguments the factory does not take (checked before calling it, so
    a typo in a config never passes silently).
    """
    try:
        factory = PREDICTORS[name]
    except KeyError:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(sorted(PREDICTORS))}") from None
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):  # builtins without a signature: let the call decide
        sig = None
    if sig is not None:
        try:
            sig.bind(**kwargs)
        except TypeError as exc:
            accepted = ", ".join(p for p in sig.parameters if p != "self") or "none"
            raise ValueError(f"predictor {name!r}: {exc} (accepted arguments: {accepted})") from None
    return factory(**kwargs)
