"""The ego's reference route and reference trajectory (paper, section IV "Methodology").

Three pieces, all in the world frame (metres, math radians), numpy only:

* :class:`RoutePath` -- the route centreline (the lane shapes of the route's edges and of the
  internal junction lanes between them, concatenated) as an arc-length-parameterised polyline.
* :func:`waypoints` -- the paper's reference route: 1000 waypoints 0.1 m apart starting at the
  ego's projection on the path, i.e. the next 100 m at 0.1 m resolution.
* :func:`reference_trajectory` -- the ego reference over the planning horizon: the ego's
  constant-velocity prediction projected onto the path, with its speed moving towards a
  desired speed capped by the speed limit, and stopping at the end of the route.

Everything is vectorised over points; one :func:`reference_trajectory` call (projection with a
hint, 1000 waypoints, N = 10 steps) takes about 0.2 ms on a 3 km, 3000-point route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from sumo_uasmpc.types import EgoState, Horizon, ReferenceTrajectory

#: Consecutive route points closer than this [m] are merged (SUMO repeats the junction point
#: where one lane shape ends and the next begins, and produces millimetre segments there).
MIN_SEGMENT = 1e-3


def _clean_polyline(points: np.ndarray, min_segment: float) -> np.ndarray:
    """Drop points closer than ``min_segment`` [m] to the previously kept one, keeping the
    first and the last point. points: (M, 2) -> (M', 2), M' <= M."""
    keep = [0]
    last = points[0]
    # A greedy scan (not a vectorised diff) so that runs of tiny segments that add up to more
    # than min_segment are still merged relative to the last *kept* point.
    for i in range(1, len(points)):
        if math.hypot(points[i, 0] - last[0], points[i, 1] - last[1]) >= min_segment:
            keep.append(i)
            last = points[i]
    if keep[-1] != len(points) - 1 and len(keep) > 1:
        keep[-1] = len(points) - 1  # end exactly at the route's last point
        # ...which may now be too close to the point before it.
        while len(keep) > 2 and math.dist(points[keep[-2]], points[keep[-1]]) < min_segment:
            del keep[-2]
        if len(keep) == 2 and math.dist(points[keep[0]], points[keep[1]]) < min_segment:
            keep = [0]
    return points[keep]


@dataclass(frozen=True, eq=False)
class RoutePath:
    """A route centreline as a polyline parameterised by arc length, world frame.

    points: (M, 2) [m] the cleaned polyline (duplicate consecutive points and segments shorter
    than ``min_segment`` removed, M >= 2); s: (M,) [m] cumulative arc length, s[0] = 0,
    s[-1] = ``length``. Construct with the raw (possibly messy) polyline:
    ``RoutePath(points)`` or ``RoutePath.from_lane_shapes([shape1, shape2, ...])``.
    Raises ``ValueError`` for non-finite input or fewer than two distinct points.
    """

    points: np.ndarray
    min_segment: float = MIN_SEGMENT  # [m]
    s: np.ndarray = field(init=False, repr=False)
    _seg_vec: np.ndarray = field(init=False, repr=False)  # (M-1, 2) segment vectors [m]
    _seg_len: np.ndarray = field(init=False, repr=False)  # (M-1,) segment lengths [m]
    _seg_heading: np.ndarray = field(init=False, repr=False)  # (M-1,) [rad]

    def __post_init__(self) -> None:
        raw = np.array(self.points, dtype=float)
        if raw.ndim != 2 or raw.shape[1] != 2 or len(raw) == 0:
            raise ValueError(f"RoutePath.points: expected shape (M, 2), got {raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise ValueError("RoutePath.points: contains non-finite values (NaN or inf)")
        if not self.min_segment > 0:
            raise ValueError(f"RoutePath.min_segment must be > 0, got {self.min_segment}")
        pts = _clean_polyline(raw, self.min_segment)
        if len(pts) < 2:
            raise ValueError("RoutePath.points: needs at least two distinct points")
        vec = np.diff(pts, axis=0)
        seg_len = np.hypot(vec[:, 0], vec[:, 1])
        s = np.concatenate(([0.0], np.cumsum(seg_len)))
        heading = np.arctan2(vec[:, 1], vec[:, 0])
        for name, arr in (("points", pts), ("s", s), ("_seg_vec", vec), ("_seg_len", seg_len),
                          ("_seg_heading", heading)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __repr__(self) -> str:
        return f"RoutePath({len(self.points)} points, length={self.length:.3f} m)"

    @staticmethod
    def from_lane_shapes(shapes: Sequence[np.ndarray], min_segment: float = MIN_SEGMENT) -> "RoutePath":
        """Concatenate lane shapes (each (M_i, 2) [m], in driving order) into one path."""
        if len(shapes) == 0:
            raise ValueError("RoutePath.from_lane_shapes: no shapes given")
        return RoutePath(np.concatenate([np.asarray(sh, dtype=float).reshape(-1, 2) for sh in shapes]),
                         min_segment)

    @property
    def length(self) -> float:
        """Total arc length [m]."""
        return float(self.s[-1])

    def _segment_index(self, s: np.ndarray) -> np.ndarray:
        """Index of the segment containing arc length ``s`` (already clamped); a vertex belongs to
        the segment that starts there, the end point to the last segment."""
        idx = np.searchsorted(self.s, s, side="right") - 1
        return np.minimum(np.maximum(idx, 0), len(self._seg_len) - 1)  # (np.clip is slower)

    def _closest(self, point: np.ndarray, s_hint: Optional[float], window: float) -> tuple[float, int, np.ndarray]:
        """(s [m], segment index, closest point (2,) [m]) of the point of the path closest to
        ``point``, among the segments overlapping [s_hint - window, s_hint + window] if a hint
        is given."""
        p = np.asarray(point, dtype=float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"RoutePath.project: point must be a finite (2,) array, got {p!r}")
        lo, hi = 0, len(self._seg_len)
        if s_hint is not None:
            if not window > 0:
                raise ValueError(f"RoutePath.project: window must be > 0, got {window}")
            h = min(max(float(s_hint), 0.0), self.length)
            last = len(self._seg_len) - 1
            lo = min(max(int(np.searchsorted(self.s, h - window, side="right")) - 1, 0), last)
            hi = min(max(int(np.searchsorted(self.s, h + window, side="right")) - 1, 0), last) + 1
        r = p - self.points[lo:hi]  # (S, 2) from segment starts to the point
        d = self._seg_vec[lo:hi]
        L = self._seg_len[lo:hi]
        t = np.minimum(np.maximum((r[:, 0] * d[:, 0] + r[:, 1] * d[:, 1]) / (L * L), 0.0), 1.0)
        ex, ey = r[:, 0] - t * d[:, 0], r[:, 1] - t * d[:, 1]  # foot of the perpendicular -> point
        j = int(np.argmin(ex * ex + ey * ey))  # ties -> the earliest segment, i.e. the smallest s
        foot = p - np.array([ex[j], ey[j]])
        return float(self.s[lo + j] + t[j] * L[j]), lo + j, foot

    def project(self, point: np.ndarray, s_hint: Optional[float] = None, window: float = 30.0) -> float:
        """Arc length [m] of the path point closest to ``point`` (2,) [m], in [0, length].

        Without ``s_hint`` the whole path is searched. With ``s_hint`` [m] (for example the
        previous step's projection) only the part within ``window`` [m] of it is, so that a route
        that passes the same place twice (loops, U-turns, overlapping lanes) does not snap to the
        wrong pass. The window is the caller's trust in the hint: the windowed answer is returned
        even if a far part of the path is closer.
        """
        return self._closest(point, s_hint, window)[0]

    def frenet(self, point: np.ndarray, s_hint: Optional[float] = None, window: float = 30.0) -> tuple[float, float]:
        """(s [m], d [m]): the projection's arc length and the signed lateral offset of ``point``
        from the path (positive to the left of the driving direction). Same search as ``project``."""
        s, j, foot = self._closest(point, s_hint, window)
        d = self._seg_vec[j] / self._seg_len[j]
        r = np.asarray(point, dtype=float) - foot
        return s, float(d[0] * r[1] - d[1] * r[0])

    def point_at(self, s) -> np.ndarray:
        """Path positions at arc lengths ``s`` (scalar or (...)) [m] -> (2,) or (..., 2) [m].
        ``s`` outside [0, length] is clamped to the path's ends."""
        s = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self.length)
        idx = self._segment_index(s)
        t = (s - np.take(self.s, idx)) / np.take(self._seg_len, idx)
        # np.take is several times faster than fancy indexing on (M, 2) arrays.
        return np.take(self.points, idx, axis=0) + t[..., None] * np.take(self._seg_vec, idx, axis=0)

    def heading_at(self, s):
        """Path heading [rad] (math convention, 0 = east, CCW positive, in (-pi, pi]) at arc
        lengths ``s`` (scalar -> float, (...) -> (...)). The polyline's heading is piecewise
        constant: at a vertex it is the heading of the segment that starts there."""
        s_arr = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self.length)
        h = np.take(self._seg_heading, self._segment_index(s_arr))
        return float(h) if np.ndim(h) == 0 else h


def waypoints(path: RoutePath, s0: float, count: int = 1000, spacing: float = 0.1) -> np.ndarray:
    """The paper's reference route: ``count`` points ``spacing`` [m] apart along ``path``,
    starting at arc length ``s0`` [m] (the ego's projection) -> (n, 2) [m].

    Point i is at arc length ``s0 + i * spacing``, so the default 1000 points at 0.1 m cover the
    100 m ahead of the ego (the last one 99.9 m ahead). Near the end of the route only the points
    that exist are returned, n < count: those with ``s0 + i * spacing <= length`` (the route's
    last point itself is included only if it falls on the grid); always n >= 1, since
    ``s0`` is clamped to [0, length] and point 0 always exists.
    """
    if count < 1:
        raise ValueError(f"waypoints: count must be >= 1, got {count}")
    if not spacing > 0:
        raise ValueError(f"waypoints: spacing must be > 0, got {spacing}")
    s0 = min(max(float(s0), 0.0), path.length)
    # 1e-9 relative slack so that a grid point landing on the end (up to rounding) is kept.
    n = min(count, int(math.floor((path.length - s0) / spacing * (1 + 1e-9) + 1e-9)) + 1)
    return path.point_at(s0 + spacing * np.arange(n))


def _max_speed_to_stop(remaining: np.ndarray, dt: float, dv: float) -> np.ndarray:
    """Largest speed v [m/s] from which a piecewise-constant speed profile that drops by at most
    ``dv`` [m/s] per step of ``dt`` [s] (v, v - dv, v - 2 dv, ..., 0) covers at most
    ``remaining`` [m] (>= 0), elementwise.

    With v = m dv + f (0 <= f < dv) the distance is dt ((m + 1) v - dv m (m + 1) / 2); it is
    increasing in v, so invert it: m is the largest integer with dt dv m (m + 1) / 2 <= remaining,
    then v = remaining / (dt (m + 1)) + dv m / 2.
    """
    r = np.maximum(remaining, 0.0)
    m = np.floor((np.sqrt(1.0 + 8.0 * r / (dt * dv)) - 1.0) / 2.0)
    return r / (dt * (m + 1.0)) + dv * m / 2.0


def speed_profile(
    v0: float,
    remaining: float,
    horizon: Horizon,
    target: float,
    speed_limit: float,
    max_accel: float,
    max_decel: float,
) -> np.ndarray:
    """Reference speeds (N,) [m/s] along the path, v_k held over [k dt, (k + 1) dt].

    From the current speed ``v0`` [m/s] (clipped to >= 0) the speed moves towards ``target``
    [m/s] by at most ``max_accel * dt`` up or ``max_decel * dt`` down per step; it is then capped
    by ``speed_limit`` at every step and by the largest speed from which the route end, still
    ``remaining`` [m] away, can be reached and stopped at while slowing down by at most
    ``max_decel * dt`` per step (see ``_max_speed_to_stop``). The total distance therefore never
    exceeds ``remaining``.
    """
    dt, n = horizon.dt, horizon.steps
    v0 = max(float(v0), 0.0)
    k = np.arange(1, n + 1)
    if v0 <= target:
        v = np.minimum(v0 + max_accel * dt * k, target)
    else:
        v = np.maximum(v0 - max_decel * dt * k, target)
    v = np.minimum(v, speed_limit)
    dv = max_decel * dt
    # Fast path (the usual case, far from the route end): the free profile already keeps a
    # feasible stopping distance at every step.
    s_before = np.concatenate(([0.0], np.cumsum(v[:-1]) * dt))  # distance covered before step k
    if np.all(v <= _max_speed_to_stop(remaining - s_before, dt, dv)):
        return v
    # Near the end: the cap depends on the distance already covered, so go step by step.
    out = np.empty(n)
    prev, travelled = v0, 0.0
    for i in range(n):
        step = min(prev + max_accel * dt, target) if prev <= target else max(prev - dv, target)
        cap = float(_max_speed_to_stop(np.array(remaining - travelled), dt, dv))
        prev = max(min(step, speed_limit, cap), 0.0)
        out[i] = prev
        travelled += prev * dt
    return out


def reference_trajectory(
    path: RoutePath,
    ego: EgoState,
    horizon: Horizon,
    desired_speed: float,
    speed_limit: float,
    max_accel: float = 2.0,
    max_decel: float = 3.0,
    s_hint: Optional[float] = None,
) -> ReferenceTrajectory:
    """The ego reference over ``horizon``: its constant-velocity prediction projected onto the
    route, moving towards the desired speed (paper, section IV "Methodology").

    1. s_0 = ``path.project(ego.position, s_hint)``; positions[0] = ``path.point_at(s_0)``.
    2. Current speed along the path: v = ego.velocity . t, t the unit tangent of the path segment
       the ego projects onto, clipped to >= 0 (the reference never reverses). This is the rate at
       which the ego's constant-velocity prediction advances along the path.
    3. Speeds v_k, k = 0..N-1 (``speed_profile``): from v towards
       ``min(desired_speed, speed_limit)`` by at most ``max_accel * dt`` [m/s] up or
       ``max_decel * dt`` down per step; capped at ``speed_limit`` at every step (an ego that is
       faster than the limit gets a reference at the limit at once; the planner's acceleration
       bounds decide how fast it actually slows down); and capped so that the reference can
       still stop at the route's end slowing down by at most ``max_decel * dt`` per step
       (if the end is closer than that braking distance from the current speed, the first step
       slows down harder: the route end is a hard stop).
    4. s_{k+1} = s_k + v_k dt, positions[k + 1] = ``path.point_at(s_{k+1})``: at the route's end
       the reference stops there and its velocities are 0.
    5. velocities[k] = (positions[k + 1] - positions[k]) / dt; on a curve their norm (chord / dt)
       is at most v_k, so never above the speed limit. path = ``waypoints(path, s_0)``.

    desired_speed, speed_limit [m/s] (>= 0, > 0); max_accel, max_decel [m/s^2] (> 0); s_hint [m]
    (e.g. the previous step's s_0) restricts the projection, see ``RoutePath.project``.
    Returns a ``ReferenceTrajectory`` with positions (N + 1, 2) and velocities (N, 2).
    """
    if not (desired_speed >= 0 and math.isfinite(desired_speed)):
        raise ValueError(f"reference_trajectory: desired_speed must be >= 0, got {desired_speed}")
    if not (speed_limit > 0 and math.isfinite(speed_limit)):
        raise ValueError(f"reference_trajectory: speed_limit must be > 0, got {speed_limit}")
    if not (max_accel > 0 and max_decel > 0):
        raise ValueError(f"reference_trajectory: max_accel and max_decel must be > 0, got {max_accel}, {max_decel}")
    s0, seg, _ = path._closest(ego.position, s_hint, 30.0)
    tangent = path._seg_vec[seg] / path._seg_len[seg]  # of the segment the ego projects onto
    v_along = float(ego.velocity @ tangent)
    target = min(float(desired_speed), float(speed_limit))
    v = speed_profile(v_along, path.length - s0, horizon, target, float(speed_limit), max_accel, max_decel)
    s = np.minimum(s0 + np.concatenate(([0.0], np.cumsum(v) * horizon.dt)), path.length)
    pos = path.point_at(s)
    return ReferenceTrajectory(
        positions=pos,
        velocities=np.diff(pos, axis=0) / horizon.dt,
        dt=horizon.dt,
        speed_limit=float(speed_limit),
        desired_speed=float(desired_speed),
        path=waypoints(path, s0),
    )
