"""Simulated perception: noisy class-probability vectors from SUMO's true classes.

SUMO knows every agent's class exactly; a real detector does not. The PUP dataset (used to
train HAICU) records a detector's *unfiltered* class probabilities, which are mostly right but
sometimes confidently wrong for a few frames in a row (a truck seen as a bus while it turns, a
cyclist seen as a pedestrian), with confusions between similar-looking classes and almost never
between a car and a pedestrian. :class:`PerceptionModel` imitates that.

The model (per agent i with true class y, per simulation step t, over ``CLASSES``):

    z_c(t) = (M [c = y] + ln A[y, c]) / noise  +  s_c (b_ic + e_ic(t))
    p(t)   = softmax(z(t))

* ``A`` (:data:`CONFUSABILITY`): symmetric class similarity, 1 on the diagonal, high between
  car/truck/bus and between motorcycle/bicycle/pedestrian (neighbours in size more than the
  ends), ~0.01-0.05 across the two groups. ``ln A`` lowers the logits of unlike classes.
* ``M`` (:data:`MARGIN`): the true class's logit lead over an equally similar class.
* ``noise`` in [0, 1] is a temperature on that structural part: the smaller, the larger the
  true class's lead. ``noise = 0`` returns exactly one-hot vectors (the limit of the formula).
* ``s_c``: 1 for the true class, ``sqrt(A[y, c])`` otherwise: random perturbations mostly hit
  confusable classes, so errors stay within the groups.
* ``b_ic ~ N(0, bias_scale^2)``: a per-agent bias drawn once per agent (this particular truck
  tends to look like a bus), from ``seed`` and a stable hash of the agent id.
* ``e_ic(t)``: per-agent AR(1) logit noise, ``e(t) = rho e(t-1) + sqrt(1 - rho^2) sigma xi(t)``
  with ``rho = correlation`` and ``xi ~ N(0, 1)``, started from its stationary law
  ``N(0, sigma^2)`` at step 0 (``sigma`` = :data:`LOGIT_NOISE_STD`). The marginal law at every
  step is the same for any ``rho``, so ``correlation`` changes only how long an error lasts
  (about ``1 / (1 - rho)`` steps), not how often the detector is wrong.

Determinism: each agent has its own random stream (from ``seed`` and the agent id) with one
draw per step, including steps that were not queried, so ``probs(agent, cls, t)`` depends only
on ``(seed, agent, cls, t)`` and the model parameters (up to float rounding), not on which other
agents or earlier steps were queried. Steps of one agent must not decrease. State is kept per
agent until :meth:`PerceptionModel.forget` or :meth:`PerceptionModel.reset`.

Calibration of the constants (``bias_scale = 0.5``, ``correlation = 0.9``, 60 agents x 300
steps): at ``noise = 0.5`` the true class is the most probable one in ~92 % of frames, its mean
probability is ~0.87, and ~3 % of frames are confidently wrong (> 0.7 on a wrong class), in runs
of ~3 steps; at ``noise = 0.25``: ~100 %, 0.99; at ``noise = 1``: ~73 %, 0.66, ~11 %.
(``tests/test_perception.py`` checks the monotonicity and structure, not these numbers.)
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from sumo_uasmpc.types import CLASSES, AgentState, Observation

__all__ = [
    "CONFUSABILITY",
    "CONFUSION_GROUPS",
    "LOGIT_NOISE_STD",
    "MARGIN",
    "PerceptionModel",
]

#: Groups of mutually confusable classes (by look and size).
CONFUSION_GROUPS: tuple[frozenset[str], ...] = (
    frozenset({"car", "truck", "bus"}),
    frozenset({"motorcycle", "bicycle", "pedestrian"}),
)

#: Class similarity A (C, C) in the order of ``CLASSES``: symmetric, 1 on the diagonal.
#: Rows/columns: car, truck, bus, motorcycle, bicycle, pedestrian.
CONFUSABILITY: np.ndarray = np.array(
    [
        # car   truck  bus    moto   bike   ped
        [1.00, 0.60, 0.25, 0.05, 0.02, 0.01],  # car
        [0.60, 1.00, 0.60, 0.02, 0.01, 0.01],  # truck
        [0.25, 0.60, 1.00, 0.01, 0.01, 0.01],  # bus
        [0.05, 0.02, 0.01, 1.00, 0.60, 0.25],  # motorcycle
        [0.02, 0.01, 0.01, 0.60, 1.00, 0.60],  # bicycle
        [0.01, 0.01, 0.01, 0.25, 0.60, 1.00],  # pedestrian
    ]
)
CONFUSABILITY.setflags(write=False)
assert CONFUSABILITY.shape == (len(CLASSES), len(CLASSES))
assert np.allclose(CONFUSABILITY, CONFUSABILITY.T)

#: M: the true class's logit lead over an equally similar class at noise = 1.
MARGIN: float = 1.5
#: sigma: stationary standard deviation of the AR(1) logit noise.
LOGIT_NOISE_STD: float = 2.0

_CLASS_INDEX = {c: i for i, c in enumerate(CLASSES)}
_LOG_A = np.log(CONFUSABILITY)
_SCALE = np.sqrt(CONFUSABILITY)  # s_c for c != y; the diagonal (1) is s_y


def _agent_key(agent_id: str) -> int:
    """Stable 64-bit key of an agent id (Python's hash() is salted per process)."""
    digest = hashlib.blake2b(agent_id.encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "little")


@dataclass
class _AgentNoise:
    """Per-agent state: its random stream, bias b (C,), AR(1) state e (C,) and its step."""

    rng: np.random.Generator
    bias: np.ndarray
    state: np.ndarray
    step: int


@dataclass
class PerceptionModel:
    """Noisy class probabilities for agents of known true class (see the module docstring).

    noise: in [0, 1], 0 = perfect (one-hot), 1 = very noisy; correlation: the AR(1)
    coefficient rho in [0, 1) of the logit noise per simulation step; bias_scale >= 0: standard
    deviation of the per-agent logit bias; seed: the random seed of the whole model.
    """

    noise: float = 0.5
    correlation: float = 0.9
    bias_scale: float = 0.5
    seed: int = 0
    _agents: dict[str, _AgentNoise] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise <= 1.0:
            raise ValueError(f"PerceptionModel.noise must be in [0, 1], got {self.noise}")
        if not 0.0 <= self.correlation < 1.0:
            raise ValueError(
                f"PerceptionModel.correlation must be in [0, 1), got {self.correlation}"
            )
        if not (self.bias_scale >= 0.0 and math.isfinite(self.bias_scale)):
            raise ValueError(f"PerceptionModel.bias_scale must be >= 0, got {self.bias_scale}")

    # -- state -------------------------------------------------------------------------

    def _agent(self, agent_id: str) -> _AgentNoise:
        st = self._agents.get(agent_id)
        if st is None:
            rng = np.random.default_rng([self.seed, _agent_key(agent_id)])
            c = len(CLASSES)
            bias = self.bias_scale * rng.standard_normal(c)
            state = LOGIT_NOISE_STD * rng.standard_normal(c)  # stationary start at step 0
            st = self._agents[agent_id] = _AgentNoise(rng, bias, state, 0)
        return st

    def _advance(self, st: _AgentNoise, step: int) -> None:
        """Run the agent's AR(1) from its current step to ``step``, one step at a time (so the
        result does not depend on which steps were queried)."""
        n = step - st.step
        if n == 0:
            return
        rho = self.correlation
        xi = st.rng.standard_normal((n, len(CLASSES)))
        innov = math.sqrt(1.0 - rho * rho) * LOGIT_NOISE_STD
        if rho == 0.0:
            st.state = innov * xi[-1]
        else:
            # e_n = rho^n e_0 + innov * sum_j rho^(n-1-j) xi_j, vectorised over the n steps
            powers = rho ** np.arange(n - 1, -1, -1, dtype=float)
            st.state = rho**n * st.state + innov * (powers @ xi)
        st.step = step

    def forget(self, agent_id: str) -> None:
        """Drop an agent's state (e.g. when it leaves the simulation); it restarts if seen again."""
        self._agents.pop(agent_id, None)

    def reset(self) -> None:
        """Drop every agent's state (start of a new episode with the same seed)."""
        self._agents.clear()

    # -- output ------------------------------------------------------------------------

    def probs(self, agent_id: str, true_class: str, step: int) -> np.ndarray:
        """Perceived class probabilities (C,) over ``CLASSES`` of ``agent_id`` at simulation step
        ``step`` (an integer >= 0, non-decreasing per agent; repeating a step gives the same
        vector). ``noise = 0`` gives exactly the one-hot vector of ``true_class``."""
        y = _CLASS_INDEX.get(true_class)
        if y is None:
            raise ValueError(f"true_class must be one of {CLASSES}, got {true_class!r}")
        if step < 0 or int(step) != step:
            raise ValueError(f"step must be an integer >= 0, got {step}")
        if self.noise == 0.0:
            return np.eye(len(CLASSES))[y]
        st = self._agent(agent_id)
        if step < st.step:
            raise ValueError(
                f"perception of {agent_id!r}: step {step} is before the last queried step {st.step}"
            )
        self._advance(st, int(step))
        base = _LOG_A[y].copy()
        base[y] += MARGIN
        z = base / self.noise + _SCALE[y] * (st.bias + st.state)
        z -= z.max()
        p = np.exp(z)
        return p / p.sum()

    def apply(self, obs: Observation, step: int) -> Observation:
        """A copy of ``obs`` whose agents' ``class_probs`` are replaced by :meth:`probs` of their
        true ``vclass`` at ``step`` (the simulation step index of ``obs``)."""
        agents = tuple(self.apply_agent(a, step) for a in obs.agents)
        return dataclasses.replace(obs, agents=agents)

    def apply_agent(self, agent: AgentState, step: int) -> AgentState:
        """``agent`` with ``class_probs`` replaced by :meth:`probs` of its true ``vclass``."""
        probs = self.probs(agent.agent_id, agent.vclass, step)
        return agent.with_class_probs(probs)
