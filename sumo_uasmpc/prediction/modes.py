"""Which modes of a forecast reach the planner: a predictor-side pruning rule.

UA-SMPC (paper, section III) constrains every mode it keeps at the same chance level p, so a
2 % mode with 20 m of spread is as much a keep-out region as the most likely one. The planner
stays the paper's; the predictor decides which modes it hands over. :class:`ModeRule`: sort the
modes by weight, keep the most probable ones until their cumulative weight reaches ``mass``
(the smallest such set), at most ``max_modes``, drop any below ``min_weight`` (the most likely
mode always stays) and renormalise the weights of the rest. ``ModeRule()`` keeps everything.

Arrays only (numpy): weights (N, K), means (N, K, T, 2) [m], covs (N, K, T, 2, 2) [m^2]. A
dropped mode gets weight 0 in :meth:`ModeRule.mask`; :meth:`ModeRule.apply_gmm` returns a
``GMMPrediction`` without it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from sumo_uasmpc.types import GMMPrediction

__all__ = ["ModeRule"]


@dataclass(frozen=True)
class ModeRule:
    """mass in (0, 1]: keep the smallest top set whose weights sum to at least this;
    max_modes: at most this many (None: no cap); min_weight in [0, 1): drop modes below it
    (after the other two, before renormalising; never the most likely one)."""

    mass: float = 1.0
    max_modes: Optional[int] = None
    min_weight: float = 0.0

    def __post_init__(self) -> None:
        if not (0 < self.mass <= 1) or not (0 <= self.min_weight < 1):
            raise ValueError(f"ModeRule: mass must be in (0, 1] and min_weight in [0, 1), got {self}")
        if self.max_modes is not None and (isinstance(self.max_modes, bool) or self.max_modes < 1):
            raise ValueError(f"ModeRule.max_modes must be >= 1 or None, got {self.max_modes!r}")

    @property
    def keeps_all(self) -> bool:
        return self.mass >= 1.0 and self.max_modes is None and self.min_weight <= 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> "ModeRule":
        return ModeRule(float(data["mass"]), None if data.get("max_modes") is None else int(data["max_modes"]),
                        float(data["min_weight"]))

    def describe(self) -> str:
        if self.keeps_all:
            return "all modes"
        parts = []
        if self.mass < 1:
            parts.append(f"smallest set covering {self.mass:g} of the weight")
        if self.max_modes is not None:
            parts.append(f"at most {self.max_modes}")
        if self.min_weight > 0:
            parts.append(f"none below {self.min_weight:g}")
        return ", ".join(parts) + ", renormalised"

    @staticmethod
    def parse(text: str) -> "ModeRule":
        """``'all'`` or comma-separated ``mass=0.9``, ``max=3``, ``min=0.05`` (ValueError otherwise)."""
        if text.strip() == "all":
            return ModeRule()
        fields = {"mass": "mass", "max": "max_modes", "min": "min_weight"}
        kwargs: dict = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, _, value = part.partition("=")
            if key not in fields or not value:
                raise ValueError(f"mode rule {text!r}: expected 'all' or mass=F,max=N,min=F")
            kwargs[fields[key]] = int(value) if key == "max" else float(value)
        return ModeRule(**kwargs)

    def label(self) -> str:
        """Short text form (the inverse of :meth:`parse`)."""
        if self.keeps_all:
            return "all"
        parts = [f"mass={self.mass:g}"] if self.mass < 1 else []
        parts += [f"max={self.max_modes}"] if self.max_modes is not None else []
        parts += [f"min={self.min_weight:g}"] if self.min_weight > 0 else []
        return ",".join(parts)

    def mask(self, weights: np.ndarray) -> np.ndarray:
        """Kept modes (N, K) bool of mixtures with weights (N, K) (each row sums to 1)."""
        w = np.asarray(weights, dtype=float)
        order = np.argsort(-w, axis=-1, kind="stable")
        ws = np.take_along_axis(w, order, -1)
        before = np.cumsum(ws, -1) - ws  # weight of the more probable modes
        keep_sorted = before < self.mass - 1e-12  # the smallest set reaching `mass`
        if self.max_modes is not None:
            keep_sorted[..., self.max_modes:] = False
        keep_sorted &= ws >= self.min_weight
        keep_sorted[..., 0] = True
        keep = np.zeros_like(keep_sorted)
        np.put_along_axis(keep, order, keep_sorted, -1)
        return keep

    def apply(self, weights: np.ndarray) -> np.ndarray:
        """Renormalised weights (N, K) with the dropped modes at 0."""
        w = np.where(self.mask(weights), weights, 0.0)
        return w / w.sum(-1, keepdims=True)

    def apply_gmm(self, pred: GMMPrediction) -> GMMPrediction:
        """The forecast without its dropped modes (kept in order of decreasing weight)."""
        if self.keeps_all:
            return pred
        keep = self.mask(pred.weights[None])[0]
        idx = np.flatnonzero(keep)
        idx = idx[np.argsort(-pred.weights[idx], kind="stable")]
        w = pred.weights[idx]
        if not math.isclose(float(w.sum()), 1.0):
            w = w / w.sum()
        return GMMPrediction(pred.agent_id, w, pred.means[idx], pred.covs[idx], pred.dt)
