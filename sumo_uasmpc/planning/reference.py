"""The ego's reference route and reference trajectory (paper, section IV "Methodology").

Three pieces, all in the world frame (metres, math radians), numpy only:

* :class:`RoutePath` -- the route centreline (the lane shapes of the route's edges and of the
  internal junction lanes between them, concatenated) as an arc-length-parameterised polyline,
  by default smoothed (SUMO's coarse junction polylines have heading jumps at their vertices),
  with a precomputed curvature and speed-cap grid (curvature cap ``sqrt(a_lat / kappa)`` and
  optional per-point lane speed limits).
* :func:`waypoints` -- the paper's reference route: 1000 waypoints 0.1 m apart starting at the
  ego's projection on the path, i.e. the next 100 m at 0.1 m resolution.
* :func:`reference_trajectory` -- the ego reference over the planning horizon: the ego's
  constant-velocity prediction projected onto the path, with its speed moving towards a
  desired speed capped by the speed limit and by a braking envelope of the speed caps ahead
  (curves, lower limits, and the end of the route, where it stops).

Everything is vectorised over points; one :func:`reference_trajectory` call (projection with a
hint, speed envelope, 1000 waypoints, N = 10 steps) takes about 0.2 ms on a 3 km route, about
0.35 ms while a speed cap ahead binds (the profile is then built step by step).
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

#: Default centreline smoothing window W [m]: the box width of the moving average (an odd number
#: of resampled points: 11 x 0.25 m), applied twice, i.e. a triangular kernel +-2.75 m wide.
#: Measured cut: ~0.2 m at the vertices of SUMO's internal junction lanes (5-point shapes, the
#: left turns of networks/four_way_*), ~0.06 m on a finely sampled 10 m arc, 0.45 m (~W / 6) at
#: a sharp 90 deg vertex (not produced by SUMO with internal links). Curvature changes only
#: within +-2.75 m of a vertex or of a curvature change.
DEFAULT_SMOOTHING = 2.75
#: Spacing [m] at which the route is resampled before smoothing (the smoothed polyline's spacing).
SMOOTHING_SPACING = 0.25
#: Wider smoothing windows, as multiples of the default, tried in turn where the smoothed
#: centreline is tighter than ``RoutePath.max_curvature`` (lane kinks of OSM and old networks
#: and lane shifts of 3 m in 3 m, which SUMO's drivers follow and a car cannot; up to 16.5 m).
WIDER_SMOOTHING = (1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0)
#: A turn widened for ``RoutePath.max_curvature`` is brought to this share of it; turns within
#: the bound are left alone. 1: every wider window cuts the corner further inwards, and 0.85
#: (steering left over for the tracker) cut two urban corners off the road (docs/reference.md).
WIDEN_TO = 1.0
#: Arc-length window [m] of the curvature estimate kappa(s) = |heading change over w| / w.
CURVATURE_WINDOW = 1.0
#: Cell size [m] of the speed-cap grid (each cell holds the minimum cap over it).
CAP_CELL = 0.5
#: Default comfortable lateral acceleration [m/s^2] of the curvature speed cap (nuPlan's
#: comfort bound is 4.89).
DEFAULT_MAX_LATERAL_ACCEL = 2.5
#: Default yaw acceleration [rad/s^2] the path's own shape may ask for: where the curvature
#: changes along the path (S-bends, curve entries), a car at speed v needs a yaw acceleration of
#: v^2 dkappa/ds, so the speed is capped at sqrt(a_yaw / |dkappa/ds|). (nuPlan's comfort bound
#: is 1.93 rad/s^2, and nuPlan's closed-loop longitudinal acceleration includes d * a_yaw.)
DEFAULT_MAX_YAW_ACCEL = 0.8
_KAPPA_EPS = 1e-9  # [1/m] curvature floor in sqrt(a_lat / kappa)


def _clean_polyline(points: np.ndarray, min_segment: float) -> np.ndarray:
    """Drop points closer than ``min_segment`` [m] to the previously kept one, keeping the
    first and the last point. points: (M, 2) -> (M', 2), M' <= M."""
    return points[_clean_indices(points, min_segment)]


def _clean_indices(points: np.ndarray, min_segment: float) -> list[int]:
    """Indices of the points ``_clean_polyline`` keeps (increasing)."""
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
    return keep


def _moving_average(pts: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average of (n, 2) points over 2 * half + 1 samples, the sequence extended
    past each end by point reflection (p[-k] = 2 p[0] - p[k]): straight lines are unchanged and
    both end points stay exactly where they are."""
    half = min(half, len(pts) - 1)
    if half <= 0:
        return pts
    ext = np.concatenate((2.0 * pts[0] - pts[half:0:-1], pts, 2.0 * pts[-1] - pts[-2:-half - 2:-1]))
    c = np.concatenate((np.zeros((1, 2)), np.cumsum(ext, axis=0)))
    w = 2 * half + 1
    out = (c[w:] - c[:-w]) / w
    out[0], out[-1] = pts[0], pts[-1]  # exact (the cumulative sums round)
    return out


def _grid_curvature(pts: np.ndarray, ds: float) -> np.ndarray:
    """|curvature| [1/m] at each point of a polyline (n, 2) resampled about every ``ds`` [m]:
    the unwrapped heading change between the segments about ``CURVATURE_WINDOW`` apart around
    the point, divided by the arc length between their midpoints (smoothing pulls the points
    of a curve closer together than ``ds``), clamped at the ends. (n,)."""
    vec = np.diff(pts, axis=0)
    theta = np.unwrap(np.arctan2(vec[:, 1], vec[:, 0]))  # (n-1,) heading of segment i
    seg = np.hypot(vec[:, 0], vec[:, 1])
    mid = np.cumsum(seg) - 0.5 * seg  # (n-1,) arc length of each segment's midpoint
    m = max(int(round(CURVATURE_WINDOW / (2.0 * ds))), 1)
    i = np.arange(len(pts))
    lo, hi = np.maximum(i - m, 0), np.minimum(i + m - 1, len(theta) - 1)  # segments around point i
    return np.abs(theta[hi] - theta[lo]) / np.maximum(mid[hi] - mid[lo], 1e-9)


def _blend_weight(mask: np.ndarray, reach: int) -> np.ndarray:
    """1 within ``reach`` samples of a True of ``mask`` (n,), then a smoothstep down to 0 over
    the next ``reach`` samples; 0 elsewhere. (n,) in [0, 1]."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return np.zeros(len(mask))
    pos = np.arange(len(mask))
    j = np.searchsorted(idx, pos)  # the first True at or after each sample
    after = np.where(j < len(idx), idx[np.minimum(j, len(idx) - 1)] - pos, np.inf)
    before = np.where(j > 0, pos - idx[np.maximum(j - 1, 0)], np.inf)
    x = np.clip((2.0 * reach - np.minimum(before, after)) / max(reach, 1), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _widen_tight_turns(res: np.ndarray, base: np.ndarray, half: int, ds: float,
                       max_curvature: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the smoothed polyline ``base`` (n, 2) (the resampled input ``res`` (n, 2), spacing
    ``ds`` [m], moving averages of 2 ``half`` + 1 samples) turns tighter than ``max_curvature``
    [1/m], blend in the same smoothing with wider windows (``WIDER_SMOOTHING`` times the
    width, the narrowest that brings the turn to ``WIDEN_TO`` of the bound): a car that cannot turn as tightly as a lane's kink
    starts its turn earlier and spreads it out, as a driver does. Each wider curve is blended
    in within the reach of its kernel around the tight points, so away from them the path is
    ``base`` exactly; where even the widest window is too tight it is used as it is.
    Returns (points (n, 2), blend weight (n,) in [0, 1]: 0 where the points are ``base``'s)."""
    out, used = base, np.zeros(len(base))
    tight = _grid_curvature(out, ds) > max_curvature
    for factor in WIDER_SMOOTHING:
        if not tight.any():
            break
        h = max(int(round(half * factor)), half + 1)
        wide = _moving_average(_moving_average(res, h), h)
        # the double average reaches 2 h samples: beyond the tight points' reach (and a ramp
        # as long) the wide curve differs from the current one only through other vertices
        b = _blend_weight(tight, 2 * h + 1)
        out = (1.0 - b)[:, None] * out + b[:, None] * wide
        used = np.maximum(used, b)
        kappa = _grid_curvature(out, ds)
        # a widened turn goes on to WIDEN_TO of the bound; a turn the car can drive is not touched
        tight = (kappa > max_curvature) | ((used > 0.0) & (kappa > WIDEN_TO * max_curvature))
    return out, used


def _smooth(pts: np.ndarray, s: np.ndarray, window: float, spacing: float,
            max_curvature: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
    """Resample the polyline (pts (M, 2), arc length s (M,)) uniformly at <= ``spacing`` [m] and
    apply a moving average of width ``window`` [m] twice (a triangular kernel: the result has a
    continuous heading and a continuous, piecewise-linear curvature). With ``max_curvature``
    [1/m], turns tighter than that are spread out with wider windows (``_widen_tight_turns``).
    Returns (smoothed points (n', 2), their arc length along the *input* polyline (n',)); the
    interior points of straight runs untouched by the smoothing are dropped."""
    n = max(int(math.ceil(s[-1] / spacing)), 1)
    sigma = np.linspace(0.0, s[-1], n + 1)
    res = np.c_[np.interp(sigma, s, pts[:, 0]), np.interp(sigma, s, pts[:, 1])]
    res[0], res[-1] = pts[0], pts[-1]
    half = int(round((window / (s[-1] / n) - 1.0) / 2.0))
    out = _moving_average(_moving_average(res, half), half)
    widened = np.zeros(n + 1, dtype=bool)
    if max_curvature is not None and half > 0 and n > 2:
        out, used = _widen_tight_turns(res, out, half, s[-1] / n, max_curvature)
        widened = used > 0.0
    # Where no input vertex is within the kernel's reach (2 half samples each way) the points
    # are exactly on the input segment: keep only the ends of such straight runs, so straight
    # roads stay 2-point segments (small arrays for projection and for the metrics' route).
    reach = (2 * half + 1) * (s[-1] / n)
    inner = s[1:-1]
    if len(inner):
        j = np.searchsorted(inner, sigma)
        near = np.minimum(np.abs(sigma - inner[np.maximum(j - 1, 0)]), np.abs(inner[np.minimum(j, len(inner) - 1)] - sigma))
        straight = (near > reach) & ~widened
    else:
        straight = ~widened
    interior = np.r_[False, straight[:-2] & straight[1:-1] & straight[2:], False]
    return out[~interior], sigma[~interior]


def lane_shape_points(shapes: Sequence[np.ndarray],
                      speed_limits: Optional[Sequence[float]] = None) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Lane shapes (each (M_i, 2) [m], in driving order) as one raw polyline (sum M_i, 2) [m] and,
    with ``speed_limits`` (one per shape [m/s]), one limit per point (the input of
    ``RoutePath(points, speed_limits=...)``)."""
    if len(shapes) == 0:
        raise ValueError("RoutePath.from_lane_shapes: no shapes given")
    arrs = [np.asarray(sh, dtype=float).reshape(-1, 2) for sh in shapes]
    limits = None
    if speed_limits is not None:
        if len(speed_limits) != len(arrs):
            raise ValueError(f"RoutePath.from_lane_shapes: {len(arrs)} shapes but {len(speed_limits)} speed limits")
        limits = np.concatenate([np.full(len(a), float(v)) for a, v in zip(arrs, speed_limits)])
    return np.concatenate(arrs), limits


@dataclass(frozen=True, eq=False)
class RoutePath:
    """A route centreline as a polyline parameterised by arc length, world frame.

    Construct with the raw (possibly messy) polyline: ``RoutePath(points)`` or
    ``RoutePath.from_lane_shapes([shape1, shape2, ...])``. Duplicate consecutive points and
    segments shorter than ``min_segment`` [m] are removed (``raw_points``, (M0, 2)); then, unless
    ``smoothing`` is 0, the polyline is resampled every <= ``SMOOTHING_SPACING`` m and smoothed by
    a moving average of width ``smoothing`` [m] applied twice (end points kept, straight runs
    away from vertices left as single segments; see ``_smooth`` and ``DEFAULT_SMOOTHING``).
    ``max_curvature`` [1/m] (optional, with smoothing): where the smoothed polyline is still
    tighter than this (the car's tightest turn), wider windows spread the turn out locally
    until it asks for ``WIDEN_TO`` of it (``WIDER_SMOOTHING``); elsewhere the path is the
    same, point for point.

    points: (M, 2) [m] the final polyline all geometry refers to (M >= 2); s: (M,) [m]
    cumulative arc length, s[0] = 0, s[-1] = ``length``.
    speed_limits: optional (M_in,) [m/s] (> 0, may be inf), one per *input* point: the limit of
    the lane that point belongs to. Each (cleaned) segment gets the lowest limit of the input
    points from its start to its end, so at a lane boundary the lower of the two limits applies
    to the segment across it (conservative by at most one segment).
    Precomputed: the curvature ``curvature(s)`` [1/m] (heading change over ``CURVATURE_WINDOW``)
    and, on ``CAP_CELL`` m cells, the largest curvature (within ``CURVATURE_WINDOW / 2``) and the
    lowest lane limit of each cell (``speed_cap(s, max_lateral_accel)``, ``caps_ahead``); the
    braking envelope over these caps is evaluated per call (it depends on the horizon's dt and
    on max_decel), see ``speed_profile``.
    Raises ``ValueError`` for non-finite input, fewer than two distinct points or bad limits.
    """

    points: np.ndarray
    min_segment: float = MIN_SEGMENT  # [m]
    speed_limits: Optional[np.ndarray] = field(default=None, kw_only=True, repr=False)  # (M_in,) [m/s]
    smoothing: float = field(default=DEFAULT_SMOOTHING, kw_only=True)  # [m], 0 = off
    max_curvature: Optional[float] = field(default=None, kw_only=True)  # [1/m], None = any
    raw_points: np.ndarray = field(init=False, repr=False)  # (M0, 2) cleaned input polyline
    s: np.ndarray = field(init=False, repr=False)
    _seg_vec: np.ndarray = field(init=False, repr=False)  # (M-1, 2) segment vectors [m]
    _seg_len: np.ndarray = field(init=False, repr=False)  # (M-1,) segment lengths [m]
    _seg_heading: np.ndarray = field(init=False, repr=False)  # (M-1,) [rad]
    _kappa_s: np.ndarray = field(init=False, repr=False)  # (K,) curvature nodes [m]
    _kappa: np.ndarray = field(init=False, repr=False)  # (K,) windowed curvature [1/m]
    _cell_lo: np.ndarray = field(init=False, repr=False)  # (C,) cap cell starts [m]
    _cell_hi: np.ndarray = field(init=False, repr=False)  # (C,) cap cell ends [m]
    _cell_kappa: np.ndarray = field(init=False, repr=False)  # (C,) max curvature in the cell [1/m]
    _cell_kappa_rate: np.ndarray = field(init=False, repr=False)  # (C,) max |dkappa/ds| in the cell [1/m^2]
    _cell_limit: np.ndarray = field(init=False, repr=False)  # (C,) min lane limit in the cell [m/s]

    def __post_init__(self) -> None:
        raw = np.array(self.points, dtype=float)
        if raw.ndim != 2 or raw.shape[1] != 2 or len(raw) == 0:
            raise ValueError(f"RoutePath.points: expected shape (M, 2), got {raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise ValueError("RoutePath.points: contains non-finite values (NaN or inf)")
        if not self.min_segment > 0:
            raise ValueError(f"RoutePath.min_segment must be > 0, got {self.min_segment}")
        if not (self.smoothing >= 0 and math.isfinite(self.smoothing)):
            raise ValueError(f"RoutePath.smoothing must be a finite window >= 0 [m], got {self.smoothing}")
        if self.max_curvature is not None and not (self.max_curvature > 0 and math.isfinite(self.max_curvature)):
            raise ValueError(f"RoutePath.max_curvature must be a finite number > 0 [1/m] or None, got {self.max_curvature}")
        limits = None
        if self.speed_limits is not None:
            limits = np.array(self.speed_limits, dtype=float).reshape(-1)
            if limits.shape != (len(raw),) or not np.all(limits > 0) or np.any(np.isnan(limits)):
                raise ValueError(f"RoutePath.speed_limits: expected {len(raw)} values > 0, got {limits!r}")
        keep = _clean_indices(raw, self.min_segment)
        if len(keep) < 2:
            raise ValueError("RoutePath.points: needs at least two distinct points")
        raw_pts = raw[keep]
        raw_s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(raw_pts, axis=0).T))))
        if self.smoothing > 0:
            pts, sigma = _smooth(raw_pts, raw_s, float(self.smoothing), SMOOTHING_SPACING, self.max_curvature)
            seg = np.hypot(*np.diff(pts, axis=0).T)
            if np.any(seg < self.min_segment):  # only in degenerate folds (e.g. tight hairpins)
                k = _clean_indices(pts, self.min_segment)
                if len(k) < 2:
                    raise ValueError("RoutePath.points: needs at least two distinct points")
                pts, sigma = pts[k], sigma[k]
        else:
            pts, sigma = raw_pts, raw_s
        vec = np.diff(pts, axis=0)
        seg_len = np.hypot(vec[:, 0], vec[:, 1])
        s = np.concatenate(([0.0], np.cumsum(seg_len)))
        heading = np.arctan2(vec[:, 1], vec[:, 0])
        arrays = {"raw_points": raw_pts, "points": pts, "s": s, "_seg_vec": vec, "_seg_len": seg_len,
                  "_seg_heading": heading}
        arrays.update(self._caps(s, heading, sigma, raw_s, keep, limits))
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @staticmethod
    def _caps(s, heading, sigma, raw_s, keep, limits) -> dict:
        """Curvature nodes and the cap cells (see the class docstring)."""
        length = float(s[-1])
        # Curvature: the unwrapped heading as a function of arc length, each vertex's turn
        # spread linearly over +-delta around it (delta = half the shorter adjacent segment,
        # at most w / 2), differenced over a window w (clamped to the path) and divided by the
        # window. Robust to short segments, since the turns of all vertices in the window add
        # up, and exact (no vertex-counting ripple) on the uniformly resampled smoothed path.
        theta = np.unwrap(heading)
        w = CURVATURE_WINDOW
        seg = np.diff(s)
        delta = 0.5 * np.minimum(np.minimum(seg[:-1], seg[1:]), w)  # (M-2,) at inner vertices
        knots = np.c_[s[1:-1] - delta, s[1:-1] + delta].reshape(-1)
        values = np.c_[theta[:-1], theta[1:]].reshape(-1)
        if len(knots) == 0:
            knots, values = np.array([0.0]), theta[:1]

        def phi(x):
            return np.interp(x, knots, values)

        n_cells = max(int(math.ceil(length / CAP_CELL)), 1)
        nodes = np.linspace(0.0, length, 2 * n_cells + 1)  # cell j: nodes 2j, 2j + 1, 2j + 2
        lo, hi = np.maximum(nodes - w / 2, 0.0), np.minimum(nodes + w / 2, length)
        signed = (phi(hi) - phi(lo)) / np.maximum(hi - lo, 1e-9)
        kappa = np.abs(signed)
        rate = np.abs(np.gradient(signed, nodes)) if len(nodes) > 1 else np.zeros_like(signed)
        # Conservative cap curvature: the largest estimate within w / 2 (so that a curve's cap
        # starts where the curve starts, not where the window is fully inside it).
        step = nodes[1] - nodes[0] if len(nodes) > 1 else w
        r = int(math.ceil(w / 2 / step)) if step > 0 else 0
        pad = np.concatenate((np.full(r, kappa[0]), kappa, np.full(r, kappa[-1])))
        dil = kappa.copy()
        for k in range(2 * r + 1):
            np.maximum(dil, pad[k:k + len(kappa)], out=dil)
        cell_kappa = np.maximum(np.maximum(dil[0:-1:2], dil[1::2]), dil[2::2])
        pad_r = np.concatenate((np.full(r, rate[0]), rate, np.full(r, rate[-1])))
        dil_r = rate.copy()
        for k in range(2 * r + 1):
            np.maximum(dil_r, pad_r[k:k + len(rate)], out=dil_r)
        cell_rate = np.maximum(np.maximum(dil_r[0:-1:2], dil_r[1::2]), dil_r[2::2])
        if limits is None:
            cell_limit = np.full(n_cells, np.inf)
        else:
            # Limit of each cleaned raw segment: the lowest of the input points it spans.
            kp = np.asarray(keep)
            seg_lim = np.minimum.reduceat(limits, kp[:-1]) if len(kp) > 1 else limits[:1]
            seg_lim = np.minimum(seg_lim, limits[kp[1:]])
            node_sigma = np.interp(nodes, s, sigma)  # raw arc length of each node
            j = np.minimum(np.maximum(np.searchsorted(raw_s, node_sigma, side="right") - 1, 0), len(seg_lim) - 1)
            lim = seg_lim[j]
            cell_limit = np.minimum(np.minimum(lim[0:-1:2], lim[1::2]), lim[2::2])
        return {"_kappa_s": nodes, "_kappa": kappa, "_cell_lo": nodes[0:-1:2].copy(),
                "_cell_hi": nodes[2::2].copy(), "_cell_kappa": cell_kappa, "_cell_kappa_rate": cell_rate,
                "_cell_limit": cell_limit}

    def __repr__(self) -> str:
        return f"RoutePath({len(self.points)} points, length={self.length:.3f} m)"

    @staticmethod
    def from_lane_shapes(shapes: Sequence[np.ndarray], min_segment: float = MIN_SEGMENT, *,
                         speed_limits: Optional[Sequence[float]] = None,
                         smoothing: float = DEFAULT_SMOOTHING,
                         max_curvature: Optional[float] = None) -> "RoutePath":
        """Concatenate lane shapes (each (M_i, 2) [m], in driving order) into one path;
        ``speed_limits`` [m/s]: optionally one per shape (the lane's limit); ``smoothing`` and
        ``max_curvature``: see the class."""
        points, limits = lane_shape_points(shapes, speed_limits)
        return RoutePath(points, min_segment, speed_limits=limits, smoothing=smoothing,
                         max_curvature=max_curvature)

    @property
    def length(self) -> float:
        """Total arc length [m]."""
        return float(self.s[-1])

    def _segment_index(self, s: np.ndarray) -> np.ndarray:
        """Index of the segment containing arc length ``s`` (already clamped); a vertex belongs to
        the segment that starts there, the end point to the last segment."""
        idx = np.searchsorted(self.s, s, side="right") - 1
        return np.minimum(np.maximum(idx, 0), len(self._seg_len) - 1)  # (np.clip is slower)

    def _window(self, s_hint: Optional[float], window: float) -> tuple[int, int]:
        """Segment range [lo, hi) overlapping [s_hint - window, s_hint + window] (all without a hint)."""
        if s_hint is None:
            return 0, len(self._seg_len)
        if not window > 0:
            raise ValueError(f"RoutePath.project: window must be > 0, got {window}")
        h = min(max(float(s_hint), 0.0), self.length)
        last = len(self._seg_len) - 1
        lo = min(max(int(np.searchsorted(self.s, h - window, side="right")) - 1, 0), last)
        hi = min(max(int(np.searchsorted(self.s, h + window, side="right")) - 1, 0), last) + 1
        return lo, hi

    def _nearest(self, p: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s (K,) [m], segment index (K,), closest point (K, 2) [m]) of points p (K, 2) among
        segments lo..hi-1."""
        r = p[:, None, :] - self.points[lo:hi]  # (K, S, 2) from segment starts to the points
        d = self._seg_vec[lo:hi]
        L = self._seg_len[lo:hi]
        t = np.minimum(np.maximum((r[..., 0] * d[:, 0] + r[..., 1] * d[:, 1]) / (L * L), 0.0), 1.0)  # (K, S)
        ex, ey = r[..., 0] - t * d[:, 0], r[..., 1] - t * d[:, 1]  # foot of the perpendicular -> point
        j = np.argmin(ex * ex + ey * ey, axis=1)  # ties -> the earliest segment, i.e. the smallest s
        k = np.arange(len(p))
        foot = p - np.stack([ex[k, j], ey[k, j]], -1)
        return self.s[lo + j] + t[k, j] * L[j], lo + j, foot

    def _closest(self, point: np.ndarray, s_hint: Optional[float], window: float) -> tuple[float, int, np.ndarray]:
        """(s [m], segment index, closest point (2,) [m]) of the point of the path closest to
        ``point``, among the segments overlapping [s_hint - window, s_hint + window] if a hint
        is given."""
        p = np.asarray(point, dtype=float)
        if p.shape != (2,) or not np.isfinite(p).all():
            raise ValueError(f"RoutePath.project: point must be a finite (2,) array, got {p!r}")
        s, j, foot = self._nearest(p[None], *self._window(s_hint, window))
        return float(s[0]), int(j[0]), foot[0]

    @staticmethod
    def _points(points: np.ndarray, caller: str) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or not np.isfinite(p).all():
            raise ValueError(f"RoutePath.{caller}: points must be a finite (K, 2) array, got shape {p.shape}")
        return p

    def project_many(self, points: np.ndarray, s_hint: Optional[float] = None, window: float = 30.0) -> np.ndarray:
        """:meth:`project` of every row of ``points`` (K, 2) [m] with the same hint and window,
        in one vectorised search -> (K,) arc lengths [m] (equal to K calls of ``project``)."""
        p = self._points(points, "project_many")
        if len(p) == 0:
            return np.zeros(0)
        return self._nearest(p, *self._window(s_hint, window))[0]

    def frenet_many(self, points: np.ndarray, s_hint: Optional[float] = None,
                    window: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`frenet` of every row of ``points`` (K, 2) [m] in one vectorised search ->
        (s (K,), d (K,)) [m] (equal to K calls of ``frenet``)."""
        p = self._points(points, "frenet_many")
        if len(p) == 0:
            return np.zeros(0), np.zeros(0)
        s, j, foot = self._nearest(p, *self._window(s_hint, window))
        d = self._seg_vec[j] / self._seg_len[j][:, None]
        r = p - foot
        return s, d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0]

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

    def curvature(self, s):
        """Unsigned curvature [1/m] at arc lengths ``s`` (scalar -> float, (...) -> (...)): the
        heading change over a ``CURVATURE_WINDOW`` m arc-length window centred at s, divided by
        the window (clamped at the path ends)."""
        k = np.interp(np.asarray(s, dtype=float), self._kappa_s, self._kappa)
        return float(k) if np.ndim(k) == 0 else k

    def speed_cap(self, s, max_lateral_accel: float = DEFAULT_MAX_LATERAL_ACCEL):
        """Pointwise speed cap [m/s] at arc lengths ``s``: min(sqrt(a_lat / kappa),
        sqrt(DEFAULT_MAX_YAW_ACCEL / |dkappa/ds|), lane limit), with kappa (and its rate) the
        largest estimate within ``CURVATURE_WINDOW / 2`` of the ``CAP_CELL`` cell containing s
        (conservative) and the lowest lane limit in that cell (inf without ``speed_limits``).
        ``max_lateral_accel`` = inf disables both curvature caps."""
        s_arr = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self.length)
        j = np.minimum(np.searchsorted(self._cell_hi, s_arr, side="left"), len(self._cell_hi) - 1)
        v = self._cell_caps(j, max_lateral_accel)
        return float(v) if np.ndim(v) == 0 else v

    def _cell_caps(self, j, a_lat: float, a_yaw: float = DEFAULT_MAX_YAW_ACCEL) -> np.ndarray:
        """Caps [m/s] of the cells ``j`` (index or slice): curvature, curvature change, lane limit."""
        with np.errstate(divide="ignore", invalid="ignore"):
            v = np.sqrt(a_lat / np.maximum(self._cell_kappa[j], _KAPPA_EPS))
            if math.isfinite(a_lat):  # a_lat = inf switches the path's shape caps off altogether
                v = np.minimum(v, np.sqrt(a_yaw / np.maximum(self._cell_kappa_rate[j], _KAPPA_EPS)))
        return np.minimum(v, self._cell_limit[j])

    def caps_ahead(self, s0: float, reach: float, below: float,
                   max_lateral_accel: float = DEFAULT_MAX_LATERAL_ACCEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cap cells overlapping [s0, s0 + reach] whose cap is below ``below`` [m/s], as
        (start, end, cap): starts and ends as distances [m] ahead of s0 (start clipped at 0),
        caps [m/s]; the input of ``speed_profile(caps=...)``."""
        i0 = int(np.searchsorted(self._cell_hi, s0, side="left"))
        i1 = int(np.searchsorted(self._cell_lo, s0 + reach, side="right"))
        v = self._cell_caps(slice(i0, i1), max_lateral_accel)
        m = v < below
        lo = np.maximum(self._cell_lo[i0:i1][m] - s0, 0.0)
        return lo, self._cell_hi[i0:i1][m] - s0, v[m]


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


def _max_speed_for_cap(distance: np.ndarray, cap: np.ndarray, dt: float, dv: float) -> np.ndarray:
    """Largest speed v [m/s] from which a piecewise-constant speed profile that drops by at most
    ``dv`` [m/s] per step of ``dt`` [s] (v, v - dv, v - 2 dv, ...) is at most ``cap`` [m/s] (>= 0)
    from ``distance`` [m] (>= 0) ahead on: the steps faster than the cap must end by then.
    Elementwise with broadcasting. The route end is the instance cap = 0 (stop within distance).

    With v = cap + u, m dv < u <= (m + 1) dv, the m + 1 fast steps cover
    D(u) = dt ((m + 1)(cap + u) - dv m (m + 1) / 2), increasing in u (with upward jumps of
    cap dt at multiples of dv when cap > 0). So m is the largest integer with
    D(m dv+) = dt (m + 1)(cap + m dv / 2) <= distance (m < 0: only v = cap fits, the first step
    already reaches the cap point), and u = min(distance / (dt (m + 1)) - cap + dv m / 2, (m + 1) dv).
    """
    r = np.maximum(distance, 0.0) * (1.0 / dt)
    c = np.asarray(cap, dtype=float)
    m = np.floor((np.sqrt((c - 0.5 * dv) ** 2 + (2.0 * dv) * r) - (c + 0.5 * dv)) * (1.0 / dv))
    mp = np.maximum(m, 0.0) + 1.0
    # (m < 0 means r < cap: then mp = 1 and u = r - cap < 0, clipped to 0 below.)
    u = np.minimum(r / mp + (0.5 * dv) * (mp - 1.0) - c, mp * dv)
    return c + np.maximum(u, 0.0)


def _envelope(x: np.ndarray, caps: tuple[np.ndarray, np.ndarray, np.ndarray], dt: float, dv: float) -> np.ndarray:
    """Speed envelope [m/s] at distances ``x`` (K,) [m] ahead: the minimum over the caps
    (start, end, cap) not yet passed (end >= x) of ``_max_speed_for_cap(start - x, cap)``
    (inf if none)."""
    lo, hi, cv = caps
    allowed = _max_speed_for_cap(lo[None, :] - x[:, None], cv[None, :], dt, dv)
    allowed = np.where(hi[None, :] >= x[:, None], allowed, np.inf)
    return allowed.min(axis=1) if allowed.shape[1] else np.full(len(x), np.inf)


#: up to this many caps ``speed_profile`` evaluates the envelope in plain floats (measured:
#: 3 us for 1 cap, 23 us for 8, 49 us for 16 against numpy's 40-60 us for any number)
_SCALAR_CAPS = 12


def _envelope_at(x: float, caps: list[tuple[float, float, float]], dt: float, dv: float) -> float:
    """``_envelope`` at one distance ``x`` [m], in plain floats (caps as (start, end, cap)
    tuples): the same operations as ``_max_speed_for_cap``, for the step-by-step part of
    ``speed_profile``, where numpy's per-call overhead on one element dominated."""
    best = math.inf
    half, inv_dt, inv_dv = 0.5 * dv, 1.0 / dt, 1.0 / dv
    for lo, hi, c in caps:
        if hi >= x:
            r = max(lo - x, 0.0) * inv_dt
            m = float(math.floor((math.sqrt((c - half) * (c - half) + (2.0 * dv) * r) - (c + half)) * inv_dv))
            mp = max(m, 0.0) + 1.0
            u = min(r / mp + half * (mp - 1.0) - c, mp * dv)
            best = min(best, c + max(u, 0.0))
    return best


def _prune_caps(caps, end: np.ndarray, v_top: float, horizon_time: float):
    """The caps (start, end, cap) that can bind, sorted by start, with the route end (a cap of 0
    at ``end``) appended: a cap >= ``v_top`` (the fastest speed the profile can have) never
    binds; among the caps starting beyond the farthest query, ``v_top * horizon_time`` [m]
    ahead, one is dominated by an earlier one that is not higher (the speed allowed by a cap
    grows with its distance and its value), so only the running minima are kept."""
    lo, hi, cv = (np.asarray(a, dtype=float).reshape(-1) for a in caps)
    keep = cv < v_top
    lo, hi, cv = np.concatenate((lo[keep], end)), np.concatenate((hi[keep], end)), np.concatenate((cv[keep], [0.0]))
    order = np.argsort(lo, kind="stable")
    lo, hi, cv = lo[order], hi[order], cv[order]
    far = lo >= v_top * horizon_time
    if np.count_nonzero(far) > 1:
        f = np.flatnonzero(far)
        run_min = np.minimum.accumulate(cv[f])
        record = np.r_[True, cv[f][1:] < run_min[:-1]]
        keep = ~far
        keep[f[record]] = True
        lo, hi, cv = lo[keep], hi[keep], cv[keep]
    return lo, hi, cv


def speed_profile(
    v0: float,
    remaining: float,
    horizon: Horizon,
    target: float,
    speed_limit: float,
    max_accel: float,
    max_decel: float,
    caps: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]] = None,
    end_decel: Optional[float] = None,
) -> np.ndarray:
    """Reference speeds (N,) [m/s] along the path, v_k held over [k dt, (k + 1) dt].

    From the current speed ``v0`` [m/s] (clipped to >= 0) the speed moves towards ``target``
    [m/s] by at most ``max_accel * dt`` up or ``max_decel * dt`` down per step (half of that on
    the first step: v_k is the mean speed over its interval of a car accelerating from v0 now); it is then capped
    by ``speed_limit`` at every step and by the speed envelope of the caps ahead: ``caps`` =
    (start (J,), end (J,), cap (J,)), distances [m] ahead of the current position and speeds
    [m/s] (e.g. ``RoutePath.caps_ahead``), plus the route end, ``remaining`` [m] away, as a cap
    of 0. The envelope (``_envelope``) is the largest speed from which every cap can still be
    met, slowing down by at most ``max_decel * dt`` per step, by a step whose whole interval is
    at or below the cap. The total distance therefore never exceeds ``remaining``.
    ``end_decel`` [m/s^2] (optional, at most ``max_decel``): the end's own envelope slows down by
    at most ``end_decel * dt`` per step instead (a red light approached gently); the other caps
    keep ``max_decel``.
    """
    dt, n = horizon.dt, horizon.steps
    v0 = max(float(v0), 0.0)
    # v_k is the mean speed over [k dt, (k + 1) dt] of a car changing speed at the given rate:
    # the first interval changes by half a step, so the positions are those of a car that
    # accelerates from v0 now (a full first step would ask the car for twice the acceleration)
    k = np.arange(1, n + 1) - 0.5
    if v0 <= target:
        v = np.minimum(v0 + max_accel * dt * k, target)
    else:
        v = np.maximum(v0 - max_decel * dt * k, target)
    v = np.minimum(v, speed_limit)
    dv = max_decel * dt
    end = np.array([max(float(remaining), 0.0)])
    if caps is None:
        allc = (end, end, np.zeros(1))
    else:
        allc = _prune_caps(caps, end, min(max(v0, target), speed_limit), n * dt)
    end_dv = None if end_decel is None or not end_decel < max_decel else max(float(end_decel), 1e-6) * dt
    # Fast path (the usual case, far from the route end and curves): the free profile already
    # respects the envelope at every step.
    s_before = np.concatenate(([0.0], np.cumsum(v[:-1]) * dt))  # distance covered before step k
    allowed = _envelope(s_before, allc, dt, dv)
    if end_dv is not None:  # the end again, braked for at its own rate (below the common one)
        allowed = np.minimum(allowed, _max_speed_for_cap(end[0] - s_before, 0.0, dt, end_dv))
    bad = np.flatnonzero(v > allowed)
    if len(bad) == 0:
        return v
    # Otherwise the cap depends on the distance already covered, so go step by step from the
    # first step that breaks it (the steps before it are the free profile).
    k0 = int(bad[0])
    out = np.empty(n)
    out[:k0] = v[:k0]
    prev, travelled = (v0 if k0 == 0 else float(v[k0 - 1])), float(s_before[k0])
    # plain floats for a few caps, numpy for many (a curve of 0.5 m cells gives 100 and more)
    cap_list = list(zip(*(a.tolist() for a in allc))) if len(allc[0]) <= _SCALAR_CAPS else None
    for i in range(k0, n):
        frac = 0.5 if i == 0 else 1.0
        step = min(prev + frac * max_accel * dt, target) if prev <= target else max(prev - frac * dv, target)
        cap = (_envelope_at(travelled, cap_list, dt, dv) if cap_list is not None
               else float(_envelope(np.array([travelled]), allc, dt, dv)[0]))
        if end_dv is not None:
            cap = min(cap, _envelope_at(travelled, [(end[0], end[0], 0.0)], dt, end_dv))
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
    max_lateral_accel: float = DEFAULT_MAX_LATERAL_ACCEL,
    stop_at: Optional[float] = None,
    speed_caps: Sequence[tuple[float, float, float]] = (),
    stop_decel: Optional[float] = None,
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
       bounds decide how fast it actually slows down); and capped by the braking envelope of
       the speed caps ahead (``RoutePath.caps_ahead``: the curvature cap
       sqrt(max_lateral_accel / kappa) and the path's lane limits, cell by cell, plus the
       route end as a cap of 0), slowing down by at most ``max_decel * dt`` per step, so that
       every step that overlaps a curve is at or below its cap and the reference slows down
       *before* the curve (if a cap is closer than that braking distance from the current
       speed, the first step slows down harder: in particular the route end is a hard stop).
    4. s_{k+1} = s_k + v_k dt, positions[k + 1] = ``path.point_at(s_{k+1})``: at the route's end
       the reference stops there and its velocities are 0.
    5. velocities[k] = (positions[k + 1] - positions[k]) / dt; on a curve their norm (chord / dt)
       is at most v_k, so never above the speed limit. path = ``waypoints(path, s_0)``.

    desired_speed, speed_limit [m/s] (>= 0, > 0); max_accel, max_decel [m/s^2] (> 0); s_hint [m]
    (e.g. the previous step's s_0) restricts the projection, see ``RoutePath.project``;
    max_lateral_accel [m/s^2] (> 0, default 2.5; inf disables the curvature cap);
    stop_at [m]: an arc length where the reference must stand still (a red light's stop line):
    it is treated exactly like the route end, so the reference brakes to a stop there.
    speed_caps: further (start [m], end [m], cap [m/s]) arc-length intervals with a speed cap,
    braked for ahead like the path's own caps (e.g. a give-way junction's approach speed).
    stop_decel [m/s^2] (optional, with ``stop_at``; below ``max_decel``): approach the stop as a
    driver approaches a red light seen ahead: the stop's braking envelope uses d = max(stop_decel,
    v^2 / (2 D)), at most ``max_decel`` (D the distance to the stop, v the current speed;
    ``speed_profile``'s ``end_decel``), so the reference brakes early at the constant rate that
    just reaches the line, or gently at ``stop_decel`` once it meets that envelope, instead of
    holding its speed and braking at ``max_decel`` at the last moment.
    Returns a ``ReferenceTrajectory`` with positions (N + 1, 2) and velocities (N, 2).
    """
    if not (desired_speed >= 0 and math.isfinite(desired_speed)):
        raise ValueError(f"reference_trajectory: desired_speed must be >= 0, got {desired_speed}")
    if not (speed_limit > 0 and math.isfinite(speed_limit)):
        raise ValueError(f"reference_trajectory: speed_limit must be > 0, got {speed_limit}")
    if not (max_accel > 0 and max_decel > 0):
        raise ValueError(f"reference_trajectory: max_accel and max_decel must be > 0, got {max_accel}, {max_decel}")
    if not max_lateral_accel > 0:
        raise ValueError(f"reference_trajectory: max_lateral_accel must be > 0, got {max_lateral_accel}")
    s0, seg, _ = path._closest(ego.position, s_hint, 30.0)
    tangent = path._seg_vec[seg] / path._seg_len[seg]  # of the segment the ego projects onto
    v_along = float(ego.velocity @ tangent)
    target = min(float(desired_speed), float(speed_limit))
    # Only caps below the fastest speed the profile can have matter, and only within the
    # horizon's travel plus the braking distance (staircase) from that speed.
    dt = horizon.dt
    v_top = min(max(v_along, target), float(speed_limit))
    reach = horizon.steps * v_top * dt + v_top * v_top / (2.0 * max_decel) + 2.0 * v_top * dt + CAP_CELL
    caps = path.caps_ahead(s0, reach, v_top, max_lateral_accel) if v_top > 0 else None
    extra = [(max(a - s0, 0.0), b - s0, c) for a, b, c in speed_caps if b >= s0 and c < v_top]
    if extra and caps is not None:
        lo, hi, cv = (np.asarray(x, dtype=float) for x in zip(*extra))
        caps = (np.r_[caps[0], lo], np.r_[caps[1], hi], np.r_[caps[2], cv])
    end = path.length if stop_at is None else min(path.length, max(float(stop_at), s0))
    end_decel = None
    if stop_at is not None and stop_decel is not None and end - s0 > 0.0 and stop_decel < max_decel:
        end_decel = min(max(float(stop_decel), max(v_along, 0.0) ** 2 / (2.0 * (end - s0))), max_decel)
    v = speed_profile(v_along, end - s0, horizon, target, float(speed_limit), max_accel, max_decel, caps,
                      end_decel=end_decel)
    s = np.minimum(s0 + np.concatenate(([0.0], np.cumsum(v) * horizon.dt)), end)
    pos = path.point_at(s)
    return ReferenceTrajectory(
        positions=pos,
        velocities=np.diff(pos, axis=0) / horizon.dt,
        dt=horizon.dt,
        speed_limit=float(speed_limit),
        desired_speed=float(desired_speed),
        path=waypoints(path, s0),
    )
