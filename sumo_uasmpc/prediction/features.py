"""Agent-centric input features of the learned predictors, and the dataset contract.

One *sample* is one agent (the "node") at one instant, in the **agent frame**: origin at the
node's current position, x axis along its current heading (``AgentState.heading``, world
frame), y axis to its left. Everything of a sample (node history, neighbour histories,
future) is expressed in that frame; ``origin`` and ``heading`` map it back to the world.

State of an agent at one history step (``STATE_FIELDS``, D = 8):
``x, y`` [m] position, ``vx, vy`` [m/s] velocity, ``ax, ay`` [m/s^2] acceleration, ``sin_h,
cos_h`` of its heading relative to the frame. Velocity and acceleration are finite
differences of the sub-sampled positions (:func:`finite_difference`: central where both
neighbours are valid, one-sided at the ends and next to gaps, 0 for isolated points). The
heading is the direction of the velocity when the speed is >= ``min_heading_speed``, else
the agent's *current* heading (an agent standing still keeps its orientation). Rows of
invalid (not observed) steps are all zeros, class probabilities included.

The same code builds the features offline (:func:`samples_from_tracks`, from 0.1 s tracks of
a whole scene) and online (:func:`features_from_observation`, from one ``Observation``, whose
``AgentState.history`` holds positions at 0.1 s, plus a :class:`ObservationBuffer` of the class
probabilities seen at earlier steps): both go through :func:`build_features`, so identical data
gives identical features (``tests/test_cvae.py`` checks it).

Neighbours of a node are the other agents of the same instant (online: the other agents of
the ``Observation`` and, with ``FeatureConfig.ego_as_neighbour``, the ego, whose history the
predictor remembers; offline: every present agent of the tracks, including ``node=False``
ones such as the ego), nearest first by current centre distance, at most ``max_neighbours``
within ``neighbour_radius``.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import numpy as np

from sumo_uasmpc.types import CLASSES, Observation

__all__ = [
    "EGO_ID",
    "NUM_CLASSES",
    "STATE_DIM",
    "STATE_FIELDS",
    "ObservationBuffer",
    "FeatureConfig",
    "SceneTracks",
    "TrajectoryBatch",
    "build_features",
    "features_from_observation",
    "finite_difference",
    "samples_from_tracks",
    "tracks_from_observations",
]

STATE_FIELDS: tuple[str, ...] = ("x", "y", "vx", "vy", "ax", "ay", "sin_h", "cos_h")
STATE_DIM: int = len(STATE_FIELDS)
NUM_CLASSES: int = len(CLASSES)


@dataclass(frozen=True)
class FeatureConfig:
    """How histories are sampled and neighbours chosen (stored with every checkpoint).

    hist_len: H + 1 history steps including the current one; hist_dt [s] between them;
    obs_dt [s]: spacing of the raw positions (``AgentState.history`` rows, track steps);
    max_neighbours: M; neighbour_radius [m]; min_heading_speed [m/s]: below it the heading
    feature is the agent's current heading instead of its velocity direction;
    ego_as_neighbour: online, the ego (from the positions the predictor has seen) is a
    neighbour candidate of every agent, as a "car" (offline: give the ego a track with
    ``node=False``, as :func:`tracks_from_observations` does).
    """

    hist_len: int = 11
    hist_dt: float = 0.2
    obs_dt: float = 0.1
    max_neighbours: int = 8
    neighbour_radius: float = 30.0
    min_heading_speed: float = 0.5
    ego_as_neighbour: bool = True

    def __post_init__(self) -> None:
        if self.hist_len < 2 or self.max_neighbours < 0:
            raise ValueError("FeatureConfig: hist_len must be >= 2 and max_neighbours >= 0")
        if not (self.obs_dt > 0 and self.hist_dt > 0 and self.neighbour_radius > 0):
            raise ValueError("FeatureConfig: obs_dt, hist_dt and neighbour_radius must be > 0")
        ratio = self.hist_dt / self.obs_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"FeatureConfig: hist_dt ({self.hist_dt}) must be a multiple of obs_dt ({self.obs_dt})"
            )

    @property
    def stride(self) -> int:
        """Raw (obs_dt) steps per history step."""
        return int(round(self.hist_dt / self.obs_dt))

    @property
    def raw_len(self) -> int:
        """Raw positions spanned by a history: (hist_len - 1) * stride + 1 (21 by default)."""
        return (self.hist_len - 1) * self.stride + 1


# ----------------------------------------------------------------------------- dataset contract


@dataclass(frozen=True)
class TrajectoryBatch:
    """A batch of B samples in their agent frames (see the module docstring); numpy arrays.

    Shapes (L = hist_len = H + 1, D = ``STATE_DIM`` = 8, C = ``NUM_CLASSES`` = 6, M = max
    neighbours, T = future steps):

    * node_hist (B, L, D) float32: node states, oldest first, last row = now (x = y = 0 there);
    * node_probs (B, L, C) float32: perceived class probabilities at the history steps;
    * node_valid (B, L) bool: the node was observed at that step (always True at the last);
    * node_class (B,) int64: true class index into ``CLASSES`` (evaluation only, never an input);
    * nbr_hist (B, M, L, D) float32: neighbour states in the *node's* frame;
    * nbr_probs (B, M, L, C) float32; nbr_valid (B, M, L) bool (all False for an empty slot);
    * future (B, T, 2) float32 [m]: node positions at ``future_dt, ..., T future_dt`` after
      now, in the node frame; future_valid (B, T) bool (False where unknown; the loss skips it);
    * origin (B, 2) float64 [m] world position of the frame origin; heading (B,) float64 [rad]
      world heading of the frame's x axis;
    * hist_dt [s] (0.2), future_dt [s] (0.3 short or 0.8 long).
    """

    node_hist: np.ndarray
    node_probs: np.ndarray
    node_valid: np.ndarray
    node_class: np.ndarray
    nbr_hist: np.ndarray
    nbr_probs: np.ndarray
    nbr_valid: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    origin: np.ndarray
    heading: np.ndarray
    hist_dt: float
    future_dt: float

    #: The array fields and their dtypes.
    ARRAYS: ClassVar[dict[str, type]] = {
        "node_hist": np.float32, "node_probs": np.float32, "node_valid": np.bool_,
        "node_class": np.int64, "nbr_hist": np.float32, "nbr_probs": np.float32,
        "nbr_valid": np.bool_, "future": np.float32, "future_valid": np.bool_,
        "origin": np.float64, "heading": np.float64,
    }

    def __post_init__(self) -> None:
        for name, dtype in self.ARRAYS.items():
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        b, l, d = self.node_hist.shape
        m = self.nbr_hist.shape[1]
        t = self.future.shape[1]
        c = self.node_probs.shape[-1]
        expected = {
            "node_probs": (b, l, c), "node_valid": (b, l), "node_class": (b,),
            "nbr_hist": (b, m, l, d), "nbr_probs": (b, m, l, c), "nbr_valid": (b, m, l),
            "future": (b, t, 2), "future_valid": (b, t), "origin": (b, 2), "heading": (b,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"TrajectoryBatch.{name}: expected shape {shape}, got {getattr(self, name).shape}"
                )
        if d != STATE_DIM:
            raise ValueError(f"TrajectoryBatch.node_hist: state dim must be {STATE_DIM}, got {d}")

    def __len__(self) -> int:
        return self.node_hist.shape[0]

    @property
    def future_steps(self) -> int:
        return self.future.shape[1]

    @property
    def current_speeds(self) -> np.ndarray:
        """(B,) [m/s] each node's speed now: the norm of its last history velocity (vx, vy),
        the one the model sees (a calibration's speed bins are looked up with it)."""
        return np.hypot(self.node_hist[:, -1, 2], self.node_hist[:, -1, 3]).astype(np.float64)

    def select(self, index) -> "TrajectoryBatch":
        """The samples at ``index`` (integer array, slice or bool mask) as a new batch."""
        return TrajectoryBatch(
            **{n: getattr(self, n)[index] for n in self.ARRAYS},
            hist_dt=self.hist_dt, future_dt=self.future_dt,
        )

    @staticmethod
    def concat(batches: Sequence["TrajectoryBatch"]) -> "TrajectoryBatch":
        """Concatenate batches with the same dt's and shapes (other than B)."""
        if not batches:
            raise ValueError("TrajectoryBatch.concat needs at least one batch")
        first = batches[0]
        for bt in batches[1:]:
            if (bt.hist_dt, bt.future_dt) != (first.hist_dt, first.future_dt):
                raise ValueError("TrajectoryBatch.concat: batches have different hist_dt/future_dt")
        return TrajectoryBatch(
            **{n: np.concatenate([getattr(bt, n) for bt in batches]) for n in TrajectoryBatch.ARRAYS},
            hist_dt=first.hist_dt, future_dt=first.future_dt,
        )

    def save_npz(self, path: Path) -> None:
        """Write the batch as a compressed ``.npz`` (float32/bool arrays; ~1 kB per sample),
        atomically (``sumo_uasmpc.files``: readers never see a partial file)."""
        from sumo_uasmpc.files import atomic_write

        arrays = {n: getattr(self, n) for n in self.ARRAYS}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:  # a file object: numpy appends no '.npz' to the name
                np.savez_compressed(fh, **arrays, hist_dt=np.float64(self.hist_dt),
                                    future_dt=np.float64(self.future_dt))

        atomic_write(Path(path), write)

    @staticmethod
    def load_npz(path: Path) -> "TrajectoryBatch":
        """Read a batch written by :meth:`save_npz`; ValueError naming the file if it is not one."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"trajectory batch file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {n: z[n] for n in TrajectoryBatch.ARRAYS}
                hist_dt, future_dt = float(z["hist_dt"]), float(z["future_dt"])
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:  # truncated, damaged, foreign
            raise ValueError(f"{path}: not a TrajectoryBatch file ({exc})") from None
        return TrajectoryBatch(**data, hist_dt=hist_dt, future_dt=future_dt)


# ----------------------------------------------------------------------------- kinematics


def finite_difference(values: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative of ``values`` (..., L, D) sampled every ``dt`` [s] -> (..., L, D).

    Like ``np.gradient`` but aware of the validity mask ``valid`` (..., L): central difference
    where both neighbouring steps are valid, one-sided where only one is, 0 where none is (and
    at invalid steps).
    """
    pair = valid[..., 1:] & valid[..., :-1]  # (..., L-1)
    diff = (values[..., 1:, :] - values[..., :-1, :]) / dt
    zero_d = np.zeros_like(diff[..., :1, :])
    zero_m = np.zeros_like(pair[..., :1])
    back, ok_b = np.concatenate([zero_d, diff], -2), np.concatenate([zero_m, pair], -1)
    fwd, ok_f = np.concatenate([diff, zero_d], -2), np.concatenate([pair, zero_m], -1)
    both = (ok_b & ok_f)[..., None]
    out = np.where(both, 0.5 * (back + fwd), np.where(ok_b[..., None], back, np.where(ok_f[..., None], fwd, 0.0)))
    return np.where(valid[..., None], out, 0.0)


def _world_kinematics(
    positions: np.ndarray, valid: np.ndarray, headings: np.ndarray, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity (A, L, 2), acceleration (A, L, 2) and heading angle (A, L) [rad] in the world
    frame from positions (A, L, 2) [m] at hist_dt, validity (A, L), current headings (A,)."""
    vel = finite_difference(positions, valid, cfg.hist_dt)
    acc = finite_difference(vel, valid, cfg.hist_dt)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    theta = np.where(speed >= cfg.min_heading_speed, np.arctan2(vel[..., 1], vel[..., 0]), headings[:, None])
    return vel, acc, theta


def build_features(
    positions: np.ndarray,
    valid: np.ndarray,
    headings: np.ndarray,
    probs: np.ndarray,
    cfg: FeatureConfig,
    candidates: Optional[np.ndarray] = None,
) -> dict[str, np.ndarray]:
    """Features of every agent of one instant (the single code path of online and offline use).

    positions (A, L, 2) [m] world positions at the history steps (hist_dt apart, last = now);
    valid (A, L) bool (the last column must be True); headings (A,) [rad] current world
    headings; probs (A, L, C) class probabilities; candidates (A,) bool: agents allowed as
    neighbours (default all). Returns the node/neighbour fields of :class:`TrajectoryBatch`
    (``node_hist``, ``node_probs``, ``node_valid``, ``nbr_hist``, ``nbr_probs``, ``nbr_valid``,
    ``origin``, ``heading``) with B = A.
    """
    a, l = valid.shape
    m = cfg.max_neighbours
    if not np.all(valid[:, -1]):
        raise ValueError("build_features: every agent must be observed at the current step")
    positions = np.where(valid[..., None], positions, 0.0)
    vel, acc, theta = _world_kinematics(positions, valid, headings, cfg)
    origin = positions[:, -1].astype(np.float64)  # (A, 2)
    c, s = np.cos(headings), np.sin(headings)

    # neighbours: nearest other candidates within the radius
    cand = np.ones(a, bool) if candidates is None else np.asarray(candidates, bool)
    dist = np.linalg.norm(origin[:, None] - origin[None], axis=-1)  # (A, A)
    ok = cand[None, :] & ~np.eye(a, dtype=bool) & (dist <= cfg.neighbour_radius)
    order = np.argsort(np.where(ok, dist, np.inf), axis=1, kind="stable")[:, :m]  # (A, m')
    order_ok = np.take_along_axis(ok, order, axis=1)
    nbr_idx = np.full((a, m), -1, dtype=np.int64)
    nbr_idx[:, : order.shape[1]] = np.where(order_ok, order, -1)

    cf, sf = c[:, None, None, None], s[:, None, None, None]

    def to_frame(v: np.ndarray) -> np.ndarray:  # (A, K, L, 2) world vectors -> the frames (R = rot)
        x, y = v[..., 0:1], v[..., 1:2]
        return np.concatenate([cf * x + sf * y, cf * y - sf * x], -1)

    def in_frames(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (A, K, L, D) of agents idx (A, K) in the frames of agents 0..A-1, and validity."""
        safe = np.maximum(idx, 0)
        pos = to_frame(positions[safe] - origin[:, None, None])
        v = to_frame(vel[safe])
        ac = to_frame(acc[safe])
        rel = theta[safe] - headings[:, None, None]
        st = np.concatenate([pos, v, ac, np.sin(rel)[..., None], np.cos(rel)[..., None]], -1)
        vmask = valid[safe] & (idx >= 0)[..., None]
        return np.where(vmask[..., None], st, 0.0), vmask

    node, node_valid = in_frames(np.arange(a)[:, None])
    nbr, nbr_valid = in_frames(nbr_idx)
    node_probs = np.where(valid[..., None], probs, 0.0)
    nbr_probs = np.where(nbr_valid[..., None], probs[np.maximum(nbr_idx, 0)], 0.0)
    node_hist = node[:, 0]
    node_hist[:, -1, :2] = 0.0  # exactly the origin (removes rounding of p - p)
    return {
        "node_hist": node_hist, "node_probs": node_probs, "node_valid": node_valid[:, 0],
        "nbr_hist": nbr, "nbr_probs": nbr_probs, "nbr_valid": nbr_valid,
        "origin": origin, "heading": np.asarray(headings, dtype=np.float64),
    }


def _rotate_to_frames(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World points (B, T, 2) -> frames given by origin (B, 2), heading (B,)."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    dx, dy = points[..., 0] - origin[:, None, 0], points[..., 1] - origin[:, None, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


# ----------------------------------------------------------------------------- offline


@dataclass(frozen=True)
class SceneTracks:
    """Raw tracks of every agent of one scene (one SUMO run), world frame, every ``dt`` seconds.

    agent_ids: (A,) names; positions (A, S, 2) [m]; headings (A, S) [rad]; present (A, S) bool:
    the agent is observed at that step (only present agents are nodes or neighbours at a step);
    class_probs (A, S, C) perceived class probabilities; classes (A,) int true class indices;
    dt [s] between steps (the feature config's ``obs_dt``); node (A,) bool: agents that get
    samples (default all; False for agents that are only neighbours, e.g. a planner-driven ego).
    """

    agent_ids: tuple[str, ...]
    positions: np.ndarray
    headings: np.ndarray
    present: np.ndarray
    class_probs: np.ndarray
    classes: np.ndarray
    dt: float = 0.1
    node: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        a = len(self.agent_ids)
        if self.node is None:
            object.__setattr__(self, "node", np.ones(a, bool))
        pos = np.asarray(self.positions, dtype=np.float64)
        s = pos.shape[1] if pos.ndim == 3 else -1
        checks = {
            "positions": (pos, (a, s, 2)),
            "headings": (np.asarray(self.headings, dtype=np.float64), (a, s)),
            "present": (np.asarray(self.present, dtype=bool), (a, s)),
            "class_probs": (np.asarray(self.class_probs, dtype=np.float64), (a, s, NUM_CLASSES)),
            "classes": (np.asarray(self.classes, dtype=np.int64), (a,)),
            "node": (np.asarray(self.node, dtype=bool), (a,)),
        }
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise ValueError(f"SceneTracks.{name}: expected shape {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)

    @property
    def steps(self) -> int:
        return self.positions.shape[1]


def samples_from_tracks(
    tracks: SceneTracks,
    future_dt: float,
    future_steps: int,
    cfg: FeatureConfig = FeatureConfig(),
    steps: Optional[Sequence[int]] = None,
    min_future: int = 1,
) -> TrajectoryBatch:
    """Training samples of a scene: every ``node`` agent present at each current step in
    ``steps`` (default: every step), with at least ``min_future`` valid future positions; the
    neighbours are all agents present at that step (nodes or not).

    future_dt [s] must be a multiple of ``tracks.dt``; history positions before the start of
    the tracks are invalid. Returns a :class:`TrajectoryBatch` (B = number of samples; possibly 0).
    """
    if abs(tracks.dt - cfg.obs_dt) > 1e-9:
        raise ValueError(f"samples_from_tracks: tracks.dt {tracks.dt} != FeatureConfig.obs_dt {cfg.obs_dt}")
    fr = future_dt / tracks.dt
    if abs(fr - round(fr)) > 1e-6 or round(fr) < 1:
        raise ValueError(f"future_dt {future_dt} must be a multiple of the track dt {tracks.dt}")
    fstride, hstride = int(round(fr)), cfg.stride
    n_steps = tracks.steps
    steps = range(n_steps) if steps is None else steps
    parts = []
    for s in steps:
        agents = np.flatnonzero(tracks.present[:, s])
        if len(agents) == 0:
            continue
        hidx = s - hstride * np.arange(cfg.hist_len - 1, -1, -1)  # (L,)
        hok = hidx >= 0
        hidx_c = np.clip(hidx, 0, n_steps - 1)
        pos = tracks.positions[agents][:, hidx_c]
        val = tracks.present[agents][:, hidx_c] & hok[None]
        probs = tracks.class_probs[agents][:, hidx_c]
        feats = build_features(pos, val, tracks.headings[agents, s], probs, cfg)
        fidx = s + fstride * np.arange(1, future_steps + 1)
        fok = fidx < n_steps
        fidx_c = np.clip(fidx, 0, n_steps - 1)
        fval = tracks.present[agents][:, fidx_c] & fok[None]
        fut = _rotate_to_frames(tracks.positions[agents][:, fidx_c], feats["origin"], feats["heading"])
        keep = (fval.sum(1) >= min_future) & tracks.node[agents]
        if not np.any(keep):
            continue
        parts.append(
            TrajectoryBatch(
                **{k: v[keep] for k, v in feats.items()},
                node_class=tracks.classes[agents][keep],
                future=np.where(fval[..., None], fut, 0.0)[keep], future_valid=fval[keep],
                hist_dt=cfg.hist_dt, future_dt=future_dt,
            )
        )
    if not parts:
        return _empty_batch(cfg, future_dt, future_steps)
    return TrajectoryBatch.concat(parts)


def _empty_batch(cfg: FeatureConfig, future_dt: float, future_steps: int) -> TrajectoryBatch:
    l, m, c, d, t = cfg.hist_len, cfg.max_neighbours, NUM_CLASSES, STATE_DIM, future_steps
    return TrajectoryBatch(
        np.zeros((0, l, d)), np.zeros((0, l, c)), np.zeros((0, l), bool), np.zeros(0, np.int64),
        np.zeros((0, m, l, d)), np.zeros((0, m, l, c)), np.zeros((0, m, l), bool),
        np.zeros((0, t, 2)), np.zeros((0, t), bool), np.zeros((0, 2)), np.zeros(0),
        cfg.hist_dt, future_dt,
    )


def tracks_from_observations(
    observations: Sequence[Observation], dt: float = 0.1, include_ego: bool = True
) -> SceneTracks:
    """Tracks from a sequence of ``Observation``s taken every ``dt`` [s] (e.g. an episode log):
    each agent's position, heading, class probabilities and true class when it was observed.
    ``include_ego``: the ego becomes agent ``EGO_ID`` (a "car" with one-hot probabilities,
    ``node=False``: a neighbour of the others, never a sample itself)."""
    ids: dict[str, int] = {EGO_ID: 0} if include_ego else {}
    for obs in observations:
        for ag in obs.agents:
            if ag.agent_id == EGO_ID:
                raise ValueError(f"an agent is called {EGO_ID!r}, the name reserved for the ego")
            ids.setdefault(ag.agent_id, len(ids))
    a, s = len(ids), len(observations)
    pos, head = np.zeros((a, s, 2)), np.zeros((a, s))
    present, probs = np.zeros((a, s), bool), np.zeros((a, s, NUM_CLASSES))
    classes = np.zeros(a, np.int64)
    node = np.ones(a, bool)
    for k, obs in enumerate(observations):
        if include_ego:
            pos[0, k], head[0, k], present[0, k], probs[0, k] = obs.ego.position, obs.ego.heading, True, _EGO_PROBS
            node[0] = False
        for ag in obs.agents:
            i = ids[ag.agent_id]
            pos[i, k], head[i, k], present[i, k], probs[i, k] = ag.position, ag.heading, True, ag.class_probs
            classes[i] = CLASSES.index(ag.vclass)
    return SceneTracks(tuple(ids), pos, head, present, probs, classes, dt, node)


# ----------------------------------------------------------------------------- online

#: Agent id of the ego in tracks built from observations.
EGO_ID: str = "__ego__"
#: The ego's class-probability vector: a car, known exactly.
_EGO_PROBS: np.ndarray = np.eye(NUM_CLASSES)[CLASSES.index("car")]


class ObservationBuffer:
    """Rolling memory of what a predictor has seen, for the parts of a history an
    ``Observation`` does not carry: each agent's perceived class probabilities and the ego's
    positions.

    ``update(obs)`` records every agent's ``class_probs`` and the ego position at ``obs.time``.
    ``class_probs(agent_id, times)`` returns them at the requested times: a time that was not
    recorded (the predictor was not called then) takes the latest record before it, else the
    earliest one after it. ``ego_positions(times)`` returns positions and a validity mask (a
    time not recorded is invalid). Records older than ``keep`` seconds before the newest update
    are dropped, and so are agents not seen for that long.
    """

    def __init__(self, keep: float = 2.5) -> None:
        self.keep = keep
        self._probs: dict[str, dict[int, np.ndarray]] = {}
        self._last_seen: dict[str, int] = {}
        self._ego: dict[int, np.ndarray] = {}

    @staticmethod
    def _tick(time: float) -> int:
        return int(round(time * 1000.0))  # [ms]: exact keys for times on a 0.1 s grid

    def update(self, obs: Observation) -> None:
        now = self._tick(obs.time)
        for ag in obs.agents:
            self._probs.setdefault(ag.agent_id, {})[now] = ag.class_probs
            self._last_seen[ag.agent_id] = now
        self._ego[now] = obs.ego.position
        oldest = now - self._tick(self.keep)
        for aid in [a for a, t in self._last_seen.items() if t < oldest]:
            del self._probs[aid], self._last_seen[aid]
        for rec in (*self._probs.values(), self._ego):
            for t in [t for t in rec if t < oldest]:
                del rec[t]

    def reset(self) -> None:
        self._probs.clear()
        self._last_seen.clear()
        self._ego.clear()

    def class_probs(self, agent_id: str, times: np.ndarray, ticks: Optional[np.ndarray] = None) -> np.ndarray:
        """Class probabilities (len(times), C) of ``agent_id`` at ``times`` [s] (``ticks``: the
        same times as :meth:`ticks`, to compute them once for many agents)."""
        rec = self._probs.get(agent_id)
        if not rec:
            raise KeyError(f"no class probabilities recorded for agent {agent_id!r}")
        ticks = self.ticks(times) if ticks is None else ticks
        found = [rec.get(t) for t in ticks.tolist()]
        if all(f is not None for f in found):  # the usual case: called at every step
            return np.array(found)
        keys = np.fromiter(rec, dtype=np.int64, count=len(rec))
        keys.sort()
        pos = np.maximum(np.searchsorted(keys, ticks, side="right") - 1, 0)  # latest record <= tick
        return np.stack([rec[int(k)] for k in keys[pos]])

    @classmethod
    def ticks(cls, times: np.ndarray) -> np.ndarray:
        """Integer keys [ms] of ``times`` [s]."""
        return np.rint(np.asarray(times, dtype=float) * 1000.0).astype(np.int64)

    def ego_positions(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego positions (len(times), 2) [m] and validity (len(times),) at ``times`` [s]."""
        pos = np.zeros((len(times), 2))
        valid = np.zeros(len(times), bool)
        for i, t in enumerate(times):
            p = self._ego.get(self._tick(t))
            if p is not None:
                pos[i], valid[i] = p, True
        return pos, valid


def features_from_observation(
    obs: Observation,
    buffer: Optional[ObservationBuffer],
    cfg: FeatureConfig = FeatureConfig(),
    future_dt: float = 0.3,
    future_steps: int = 0,
) -> TrajectoryBatch:
    """Features of every agent of ``obs`` (B = len(obs.agents), same order) for inference.

    Each agent's ``history`` (rows ``obs_dt`` apart, last = now) is sub-sampled every
    ``cfg.stride`` rows back from the last; missing rows (short or absent history) are invalid.
    ``AgentState.velocity`` is not used: velocities come from the positions, as in training.
    Class probabilities at the history steps and the ego's past positions come from
    ``buffer`` (call ``buffer.update(obs)`` first); ``buffer=None`` repeats the current class
    vector at every valid step and knows only the ego's current position. The future fields
    are zeros with ``future_valid`` False (T = ``future_steps``).
    """
    agents = obs.agents
    a, l, stride = len(agents), cfg.hist_len, cfg.stride
    if a == 0:
        return _empty_batch(cfg, future_dt, future_steps)
    n = a + 1 if cfg.ego_as_neighbour else a
    pos = np.zeros((n, l, 2))
    val = np.zeros((n, l), bool)
    probs = np.zeros((n, l, NUM_CLASSES))
    times = obs.time - cfg.hist_dt * np.arange(l - 1, -1, -1)
    ticks = ObservationBuffer.ticks(times)
    for i, ag in enumerate(agents):
        if ag.history is not None:
            rows = len(ag.history) - 1 - stride * np.arange(l - 1, -1, -1)  # (L,)
            rows_c = np.maximum(rows, 0)
            pos[i] = ag.history[rows_c]
            val[i] = (rows >= 0) & ag.history_valid[rows_c]
        pos[i, -1], val[i, -1] = ag.position, True  # the current position is always known
        probs[i] = ag.class_probs if buffer is None else buffer.class_probs(ag.agent_id, times, ticks)
    headings = [ag.heading for ag in agents]
    if cfg.ego_as_neighbour:
        if buffer is not None:
            pos[a], val[a] = buffer.ego_positions(times)
        pos[a, -1], val[a, -1] = obs.ego.position, True
        probs[a] = _EGO_PROBS
        headings.append(obs.ego.heading)
    feats = build_features(pos, val, np.array(headings), probs, cfg)
    classes = np.array([CLASSES.index(ag.vclass) for ag in agents], np.int64)
    return TrajectoryBatch(
        **{k: v[:a] for k, v in feats.items()}, node_class=classes, future=np.zeros((a, future_steps, 2)),
        future_valid=np.zeros((a, future_steps), bool), hist_dt=cfg.hist_dt, future_dt=future_dt,
    )
