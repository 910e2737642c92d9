"""Swing wide where the car's body would leave the road: the reference path's footprint check.

A car whose centre follows a lane's centreline exactly still sweeps over the road's edge where
the lane turns tighter than the body allows: netgenerate's grids turn right on a 1.6 m radius
inside a junction that ends at the corner of the block, and a 4.8 m x 1.8 m car on that turn
(or on the 4.25 m circle the reference spreads it to, ``RoutePath.max_curvature``) puts its
inner rear corner 0.6-0.9 m over the block's corner. A driver swings wide there. So does the
reference: where the footprint of a car driving the path leaves the drivable surface by more
than ``TRIGGER_M``, the route centreline is shifted sideways, away from the side that leaves,
by a smooth bump over the stretch (flat over it, raised-cosine ramps of ``RAMP_M`` either
side), and the path is built again (smoothed and spread as before), the shift growing by
``SHIFT_STEP_M`` until the footprint stays on the road (within ``TARGET_M``) or the shift
reaches ``MAX_SHIFT_M``. A route whose footprint stays on the road keeps its path unchanged,
point for point.

The footprint model is a kinematic bicycle in steady state on the path: its centre on the
path, its heading the path's tangent minus asin(b kappa) (b = ``rear_axle_to_center``, kappa
the signed curvature), since the rear axle, not the centre, moves along the heading; this is
what makes the rear inner corner cut inside the centre's curve (off-tracking).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from sumo_uasmpc.planning.reference import RoutePath

#: [m] a path whose footprints reach at most this far beyond the drivable surface is left
#: alone (the metric fails a corner 0.3 m out); one that reaches further is shifted until its
#: footprints stay within ``TARGET_M``: the tracked car runs up to about 0.2 m wider than the
#: steady-state footprint in and out of a tight turn (0.32 m at a netgenerate corner with a
#: target of 0.1 m).
TRIGGER_M = 0.1
TARGET_M = 0.0
#: [m] spacing of the footprints checked along the path.
CHECK_SPACING_M = 0.5
#: [m] growth of a bump's shift per pass, and its largest value.
SHIFT_STEP_M = 0.25
MAX_SHIFT_M = 2.5
#: [m] length of each raised-cosine ramp of a bump, and the gap above which two stretches
#: that leave the road get bumps of their own.
RAMP_M = 10.0
GAP_M = 5.0
#: [m] spacing of the centreline points inserted under a bump before it is shifted.
RESAMPLE_M = 0.5


@dataclass(frozen=True)
class Footprint:
    """The car's rectangle: length, width [m] and the rear axle's distance behind the centre [m]."""

    length: float
    width: float
    rear_axle_to_center: float


@dataclass(frozen=True)
class Bump:
    """A sideways shift of the centreline: ``shift`` [m] (+ left of the driving direction)
    over raw arc lengths [lo, hi] [m], ramped in and out over ``RAMP_M`` either side."""

    lo: float
    hi: float
    shift: float

    def at(self, sigma: np.ndarray) -> np.ndarray:
        """(n,) [m] the shift at raw arc lengths sigma (n,)."""
        before = np.clip((sigma - (self.lo - RAMP_M)) / RAMP_M, 0.0, 1.0)
        after = np.clip(((self.hi + RAMP_M) - sigma) / RAMP_M, 0.0, 1.0)
        ramp = np.minimum(before, after)
        return self.shift * 0.5 * (1.0 - np.cos(math.pi * ramp))


def footprint_corners(path: RoutePath, s: np.ndarray, car: Footprint) -> np.ndarray:
    """(n, 4, 2) [m] corners of the steady-state footprint centred at the path's arc lengths s
    (n,) [m] (front left, front right, rear right, rear left)."""
    centre = path.point_at(s)
    ds = 0.5
    chord = path.point_at(s + ds) - path.point_at(s - ds)  # the tangent, to O(kappa^2 ds^2)
    tangent = np.arctan2(chord[:, 1], chord[:, 0])
    turn = np.unwrap(np.stack([path.heading_at(s - 2 * ds), path.heading_at(s + 2 * ds)]), axis=0)
    kappa = np.sign(turn[1] - turn[0]) * path.curvature(s)  # signed, left positive [1/m]
    heading = tangent - np.arcsin(np.clip(car.rear_axle_to_center * kappa, -1.0, 1.0))
    fwd = np.stack([np.cos(heading), np.sin(heading)], -1)
    left = np.stack([-fwd[:, 1], fwd[:, 0]], -1)
    hl, hw = 0.5 * car.length, 0.5 * car.width
    signs = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])  # (forward, left)
    return centre[:, None, :] + signs[None, :, :1] * hl * fwd[:, None, :] + signs[None, :, 1:] * hw * left[:, None, :]


def excursions(path: RoutePath, surface, car: Footprint, end: Optional[float] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprints every ``CHECK_SPACING_M`` along the path, one car length from its start to
    one before arc length ``end`` [m] (at the ends the body reaches past the route's first and
    last lanes, which no sideways shift changes): their arc lengths s (n,) [m], each corner's
    distance outside ``surface`` (n, 4) [m] (0 inside) and each corner's side of the path
    (n, 4) (+1 left, -1 right)."""
    import shapely

    stop = path.length if end is None else min(float(end), path.length)
    s = np.arange(car.length, stop - car.length + 1e-9, CHECK_SPACING_M)
    corners = footprint_corners(path, s, car)
    out = shapely.distance(surface, shapely.points(corners.reshape(-1, 2))).reshape(len(s), 4)
    side = np.where(np.arange(4) % 3 == 0, 1.0, -1.0)  # corners 0 and 3 are on the left
    return s, out, np.broadcast_to(side, out.shape)


def _stretches(s: np.ndarray, bad: np.ndarray) -> list[tuple[float, float]]:
    """Arc-length ranges [m] of the flagged samples, split at gaps above ``GAP_M``."""
    idx = np.flatnonzero(bad)
    if len(idx) == 0:
        return []
    out, start, prev = [], s[idx[0]], s[idx[0]]
    for x in s[idx[1:]]:
        if x - prev > GAP_M:
            out.append((start, prev))
            start = x
        prev = x
    out.append((start, prev))
    return out


def _shifted(points: np.ndarray, limits: Optional[np.ndarray], bumps: list[Bump]) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """The raw centreline (M, 2) [m] with points inserted every ``RESAMPLE_M`` under the bumps
    and every point moved sideways by the bumps' sum; ``limits`` (M,) [m/s] follow (an inserted
    point takes the lower limit of its segment's ends, so every segment keeps its limit)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    sigma = np.concatenate(([0.0], np.cumsum(seg)))
    pts, sig, lim = [points[:1]], [sigma[:1]], [] if limits is None else [limits[:1]]
    for i in range(len(seg)):
        a, b = sigma[i], sigma[i + 1]
        covered = any(a < bp.hi + RAMP_M and b > bp.lo - RAMP_M for bp in bumps)
        k = int(math.ceil(seg[i] / RESAMPLE_M)) if covered and seg[i] > RESAMPLE_M else 1
        t = np.arange(1, k + 1) / k
        pts.append(points[i] + t[:, None] * (points[i + 1] - points[i]))
        sig.append(a + t * (b - a))
        if limits is not None:
            inner = np.full(k, min(limits[i], limits[i + 1]))
            inner[-1] = limits[i + 1]
            lim.append(inner)
    pts, sig = np.concatenate(pts), np.concatenate(sig)
    # left normals: at a vertex the mean of its two segments' (a straight run: the segment's)
    d = np.diff(pts, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    tang = np.concatenate((d[:1], d[:-1] + d[1:], d[-1:]))
    tang /= np.maximum(np.hypot(tang[:, 0], tang[:, 1]), 1e-12)[:, None]
    normal = np.stack([-tang[:, 1], tang[:, 0]], -1)
    shift = sum(bp.at(sig) for bp in bumps)
    return pts + shift[:, None] * normal, (None if limits is None else np.concatenate(lim))


def clear_of_road_edges(points: np.ndarray, limits: Optional[np.ndarray], build: Callable[[np.ndarray, Optional[np.ndarray]], RoutePath],
                        surface, car: Footprint, end_of: Callable[[RoutePath], float]) -> tuple[RoutePath, list[Bump]]:
    """The path ``build(points, limits)`` of the raw route centreline points (M, 2) [m] (lane
    limits (M,) [m/s] or None), swung wide where its footprint leaves ``surface`` (a shapely
    geometry, the drivable area) by more than ``TRIGGER_M`` (see the module docstring), up to
    the arc length ``end_of(path)`` [m]. Returns (path, bumps applied); no bumps: the path of
    the unshifted points. When no shift within ``MAX_SHIFT_M`` keeps the footprint on the road
    the path with the smallest largest excursion is returned."""
    path = build(points, limits)
    s, out, side = excursions(path, surface, car, end_of(path))
    worst = float(out.max(initial=0.0))
    if worst <= TRIGGER_M:
        return path, []
    raw = RoutePath(points, smoothing=0.0)
    best = (worst, path, [])
    bumps: list[Bump] = []
    for _ in range(int(round(MAX_SHIFT_M / SHIFT_STEP_M)) * 2):
        bad = out.max(1) > TARGET_M
        grown = False
        for lo, hi in _stretches(s, bad):
            sel = (s >= lo) & (s <= hi)
            k = np.unravel_index(np.argmax(np.where(sel[:, None], out, -1.0)), out.shape)
            away = -float(side[k])  # shift away from the side that leaves the road
            sig = raw.project_many(path.point_at(np.array([lo, hi])))
            rlo, rhi = float(min(sig)), float(max(sig))
            # a stretch grows the bump on its side that covers it; one that needs the other side
            # (the body leaving the road on both sides a few metres apart) gets its own, so the
            # two requests make an S-shaped swing instead of cancelling in one bump
            hit = next((j for j, bp in enumerate(bumps) if rlo < bp.hi + RAMP_M and rhi > bp.lo - RAMP_M
                        and bp.shift * away > 0), None)
            if hit is None:
                bumps.append(Bump(rlo, rhi, away * SHIFT_STEP_M))
            else:
                bp = bumps[hit]
                shift = bp.shift + away * SHIFT_STEP_M
                if abs(shift) > MAX_SHIFT_M:
                    continue
                bumps[hit] = Bump(min(bp.lo, rlo), max(bp.hi, rhi), shift)
            grown = True
        if not grown:  # every bump at its limit: nothing left to try
            break
        pts, lim = _shifted(points, limits, bumps)
        path = build(pts, lim)
        s, out, side = excursions(path, surface, car, end_of(path))
        worst = float(out.max(initial=0.0))
        if worst < best[0]:
            best = (worst, path, list(bumps))
        if worst <= TARGET_M:
            break
    return best[1], best[2]
