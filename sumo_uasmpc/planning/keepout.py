"""Where the overlap rectangles of the keep-out regions point, step by step.

The paper sizes the overlap rectangle R^i (ego footprint (+) agent footprint, bounded by a
rectangle) once per solve, with both current headings, and aligns it with the ego's current
heading for every step of the horizon. Over a 3 s horizon in a turn the ego and the agents
rotate by up to 90 degrees, and that rectangle then points the wrong way: it is too long across
the lane the ego turns into (a pedestrian waiting at the kerb blocks a right turn) and too short
along it. ``UASMPCConfig.keepout_frame='path'`` therefore aligns the rectangle of step k with
the ego's *reference* heading at step k and sizes it with the agent's *predicted* heading at
step k (the direction of its predicted mean motion); ``'current'`` is the paper's rectangle.
With 'current' the rectangle is the bounding box, in the ego's frame, of the Minkowski sum of
the two footprints (``collision.overlap_half_extents``); with 'path' it is the smaller (by
area) of that box and the box in the agent's frame of that step (footprints' roles swapped):
both contain the sum, and the agent's frame is much tighter for a long agent at a small angle
(a bus beside an ego still in its turn).

All functions work in any frame as long as every input is in the same one (the planner uses
its own frame, the renderers the world frame). Angles [rad], positions [m].
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from sumo_uasmpc.planning.collision import overlap_half_extents_array
from sumo_uasmpc.planning.config import KEEPOUT_FRAMES

__all__ = ["KEEPOUT_FRAMES", "reference_headings", "motion_headings", "ego_headings", "overlap_geometry"]

_STILL_STEP = 1e-3  # [m] reference displacements below this carry the previous heading
_STILL_SPEED = 0.5  # [m/s] predicted mean speeds below this carry the previous heading
_TIGHTER = 1e-6  # the agent-frame box is taken only when its area is smaller by more than this share


def _carry(angles: np.ndarray, moving: np.ndarray, start: np.ndarray) -> np.ndarray:
    """angles (..., N) where ``moving``, else the last moving step's angle (``start`` (...)
    before the first one). Vectorised: the index of the last moving step at or before each
    step is a running maximum."""
    if moving.all():  # the usual case: nothing to carry
        return angles
    n = angles.shape[-1]
    last = np.maximum.accumulate(np.where(moving, np.arange(n), -1), axis=-1)
    carried = np.take_along_axis(angles, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, carried, np.asarray(start, float)[..., None])


def reference_headings(positions: np.ndarray, path: Optional[np.ndarray], fallback: float) -> np.ndarray:
    """(N,) heading of the reference at steps 1..N: the direction of ``positions[k] -
    positions[k-1]`` (positions (N + 1, 2)). Where the reference stands still (a stop line)
    the previous heading is carried; before any motion, the direction of the route ``path``
    (P, 2) at its start, else ``fallback`` (the ego's heading)."""
    pos = np.asarray(positions, float)
    d = pos[1:] - pos[:-1]
    start = float(fallback)
    if path is not None and len(path) >= 2:
        far = path[min(len(path) - 1, 10)] - path[0]  # ~1 m of route (0.1 m spacing)
        if np.hypot(*far) > _STILL_STEP:
            start = float(np.arctan2(far[1], far[0]))
    return _carry(np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]) > _STILL_STEP, np.array(start))


def motion_headings(start: np.ndarray, means: np.ndarray, heading: np.ndarray, dt: float) -> np.ndarray:
    """(..., N) predicted headings from mean motion: the direction of ``means[..., k, :] -
    means[..., k-1, :]`` (means (..., N, 2), step 0 from ``start`` (..., 2)); slower than
    0.5 m/s the previous heading is carried, starting from the current ``heading`` (...)."""
    means = np.asarray(means, float)
    d = np.empty(np.broadcast_shapes(means.shape, np.shape(start)[:-1] + (1, 2)))
    d[..., 0, :] = means[..., 0, :] - np.asarray(start, float)
    d[..., 1:, :] = means[..., 1:, :] - means[..., :-1, :]
    moving = np.hypot(d[..., 0], d[..., 1]) > _STILL_SPEED * dt
    return _carry(np.arctan2(d[..., 1], d[..., 0]), moving, np.broadcast_to(heading, moving.shape[:-1]))


#: [m] distance over which the ego's heading error is assumed to settle onto the reference's
#: (chosen for the tracker's former 1 s preview at about 5 m/s, ``sim/vehicle.py``; kept with
#: its 2 s preview, which settles no later)
EGO_HEADING_SETTLE = 5.0


def ego_headings(ref_headings: np.ndarray, ref_positions: np.ndarray, ego_heading: float,
                 settle: float = EGO_HEADING_SETTLE) -> np.ndarray:
    """(N,) headings [rad] the ego is expected to have at steps 1..N: the reference's
    ``ref_headings`` (N,) plus the ego's current heading error e = ego_heading - ref_headings[0]
    (wrapped), decaying as exp(-s_k / settle) with s_k [m] the distance along the reference
    ``ref_positions`` (N + 1, 2) to step k. A car reaches the reference's heading only while
    it moves, over its tracker's preview: standing still it keeps its heading, and the box at
    the reference's heading alone missed a pedestrian that a slow right turn then touched."""
    ref = np.asarray(ref_headings, float)
    if len(ref) == 0:
        return ref.copy()
    err = (float(ego_heading) - ref[0] + np.pi) % (2 * np.pi) - np.pi
    pos = np.asarray(ref_positions, float)
    step = pos[1:] - pos[:-1]
    seg = np.hypot(step[:, 0], step[:, 1])
    return ref + err * np.exp(-np.cumsum(seg) / settle)


def overlap_geometry(frame: str, ego_length: float, ego_width: float, ego_heading: float,
                     ref_headings: np.ndarray, agent_length, agent_width, agent_heading,
                     agent_position: np.ndarray, means: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Half-extents (..., N, 2) [m] of the overlap rectangles and the angle (..., N) [rad] of
    their axes, for agents whose mode means are ``means`` (..., N, 2) with leading shape S
    (e.g. (M, A)); ``agent_length``, ``agent_width``, ``agent_heading`` broadcast to S (or to
    its trailing dimensions), ``agent_position`` to S + (2,). ``ref_headings`` (N,): the ego
    reference's headings (``reference_headings``), used by ``frame='path'``; ``'current'``
    uses ``ego_heading`` and ``agent_heading`` for every step (the paper). For 'path' the
    planner passes the ego's expected headings (``ego_headings``) as ``ref_headings``, and a
    row's rectangle is aligned with the ego's heading or with the agent's predicted one,
    whichever bounds the Minkowski sum with the smaller area."""
    means = np.asarray(means, float)
    shape = means.shape[:-1]  # S + (N,)
    lead = shape[:-1]
    # per-agent values get a step axis and broadcast in the arithmetic (no copies to shape S)
    a_len, a_wid = (np.asarray(v, float)[..., None] for v in (agent_length, agent_width))
    a_head = np.broadcast_to(np.asarray(agent_heading, float), lead)
    if frame == "current":
        angle = np.full(shape, float(ego_heading))
        rel = np.broadcast_to((a_head - ego_heading)[..., None], shape)
    elif frame == "path":
        ego_angle = np.asarray(ref_headings, float)  # (N,), broadcast against (..., N)
        start = np.broadcast_to(np.asarray(agent_position, float), lead + (2,))
        agent_angle = motion_headings(start, means, a_head, dt)
        rel = agent_angle - ego_angle
        in_ego = overlap_half_extents_array(ego_length, ego_width, a_len, a_wid, rel)
        # the same Minkowski sum bounded in the agent's frame: tighter for a long agent at a
        # small angle (a 12 m bus 0.3 rad off the ego's heading: half-width 2.8 m, not 3.9 m)
        in_agent = overlap_half_extents_array(a_len, a_wid, ego_length, ego_width, rel)
        agent_box = np.prod(in_agent, axis=-1) < np.prod(in_ego, axis=-1) * (1.0 - _TIGHTER)
        half = np.where(agent_box[..., None], in_agent, in_ego)
        return half, np.where(agent_box, agent_angle, ego_angle)
    else:
        raise ValueError(f"keep-out frame must be one of {'|'.join(KEEPOUT_FRAMES)}, got {frame!r}")
    return overlap_half_extents_array(ego_length, ego_width, a_len, a_wid, rel), np.array(angle)
