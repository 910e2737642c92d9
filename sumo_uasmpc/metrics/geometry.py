"""Geometry for the closed-loop metrics: oriented footprints, bearings and route projection.

Conventions (see ``sumo_uasmpc.types``): world frame in metres, headings in radians
(0 = east, counter-clockwise), positions are footprint **centres**. Corner order follows
nuPlan's oriented box: front-left, rear-left, rear-right, front-right, so the front bumper
is the segment between corners 0 and 3.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon

#: nuPlan's ego (Chrysler Pacifica) has its rear axle 1.461 m behind the centre of a
#: 5.176 m long box; nuPlan measures "agent ahead / behind" bearings from the rear axle,
#: so we place our rear axle at the same fraction of the ego length behind the centre.
REAR_AXLE_TO_CENTER_FRACTION: float = 1.461 / 5.176


def footprint_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners of oriented rectangles, vectorised over any broadcastable input shape S.

    x, y: centres [m]; heading [rad]; length, width [m]. Returns (*S, 4, 2) [m] in the
    order front-left, rear-left, rear-right, front-right.
    """
    x, y, heading, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (x, y, heading, length, width))
    )
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    # Local (longitudinal, lateral) signs of FL, RL, RR, FR.
    lon = np.array([1.0, -1.0, -1.0, 1.0])
    lat = np.array([1.0, 1.0, -1.0, -1.0])
    dl = hl[..., None] * lon  # (*S, 4)
    dw = hw[..., None] * lat
    cx = x[..., None] + c[..., None] * dl - s[..., None] * dw
    cy = y[..., None] + s[..., None] * dl + c[..., None] * dw
    return np.stack([cx, cy], axis=-1)


def footprint(x: float, y: float, heading: float, length: float, width: float) -> Polygon:
    """The oriented footprint of one vehicle as a shapely Polygon.

    x, y: centre [m]; heading [rad, 0 = east, CCW]; length, width [m].
    Vertices in nuPlan's order (front-left, rear-left, rear-right, front-right).
    """
    return Polygon(footprint_corners(x, y, heading, length, width))


def footprints(x, y, heading, length, width) -> np.ndarray:
    """Vectorised :func:`footprint`: an object array of Polygons of the broadcast shape S."""
    return shapely.polygons(footprint_corners(x, y, heading, length, width))


def rear_axle(x, y, heading, length, rear_axle_to_center=None) -> np.ndarray:
    """Rear-axle positions (*S, 2) [m] of vehicles with centre (x, y), heading and length:
    ``rear_axle_to_center`` [m] behind the centre, or nuPlan's fraction of the length if None."""
    d = (REAR_AXLE_TO_CENTER_FRACTION * np.asarray(length, dtype=float) if rear_axle_to_center is None
         else np.asarray(rear_axle_to_center, dtype=float))
    return np.stack([x - d * np.cos(heading), y - d * np.sin(heading)], axis=-1)


def bearing_from(origin: np.ndarray, heading, points: np.ndarray) -> np.ndarray:
    """Unsigned angle [rad, in 0..pi] between a heading and the direction to each point.

    origin: (..., 2) [m]; heading: (...) [rad]; points: (..., 2) [m] (broadcastable).
    nuPlan's ``get_agent_relative_angle``: 0 = straight ahead, pi = straight behind.
    A point at the origin itself gets angle 0 (nuPlan would divide by zero).
    """
    d = np.asarray(points, dtype=float) - np.asarray(origin, dtype=float)
    ang = np.arctan2(d[..., 1], d[..., 0]) - np.asarray(heading, dtype=float)
    return np.abs((ang + np.pi) % (2.0 * np.pi) - np.pi)


def polyline_arclength(route: np.ndarray) -> np.ndarray:
    """Cumulative arc length (M,) [m] of a polyline (M, 2) [m], starting at 0."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_onto_route(points: np.ndarray, route: np.ndarray, max_jump: float = 10.0) -> np.ndarray:
    """Arc length [m] along ``route`` of the closest route point to each of ``points``.

    points: (N, 2) [m], a trajectory in time order; route: (M, 2) [m] polyline, M >= 2.
    Returns (N,) [m]. The first point is projected globally; every later point only onto
    the part of the route within ``max_jump`` metres of arc length from the previous
    projection (falling back to the global projection when that window is empty), so a
    route that passes close to itself (a loop, a U-turn) cannot make progress jump.
    Points beyond the route ends are clamped to its ends (0 or the total length).
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    route = np.asarray(route, dtype=float)
    a, b = route[:-1], route[1:]
    ab = b - a
    seg_len2 = np.einsum("ij,ij->i", ab, ab)
    keep = seg_len2 > 1e-12  # repeated route points make zero-length segments
    a, ab, seg_len2 = a[keep], ab[keep], seg_len2[keep]
    if len(a) == 0:
        raise ValueError("route: needs at least two distinct points")
    s0 = polyline_arclength(route)[:-1][keep]  # arc length at each segment start
    seg_len = np.sqrt(seg_len2)

    # Projection of every point on every segment, (N, S): fine for N ~ 1e3, S ~ 1e3.
    ap = points[:, None, :] - a[None, :, :]
    u = np.clip(np.einsum("nsk,sk->ns", ap, ab) / seg_len2, 0.0, 1.0)
    foot = a[None] + u[..., None] * ab[None]
    dist2 = np.sum((points[:, None, :] - foot) ** 2, axis=-1)
    s_all = s0[None, :] + u * seg_len[None, :]

    out = np.empty(len(points))
    if len(points) == 0:
        return out
    j = int(np.argmin(dist2[0]))
    out[0] = s_all[0, j]
    seg_end = s0 + seg_len
    for n in range(1, len(points)):
        window = (seg_end >= out[n - 1] - max_jump) & (s0 <= out[n - 1] + max_jump)
        if window.any():
            d = np.where(window, dist2[n], np.inf)
        else:
            d = dist2[n]
        j = int(np.argmin(d))
        out[n] = s_all[n, j]
    return out


def min_distance_series(ego, agents) -> np.ndarray:
    """Per ego step, the footprint-to-footprint distance [m] to the nearest agent at that time.

    ego: DataFrame with t, x, y, heading, length, width (one row per step); agents: DataFrame
    with t, x, y, heading, length, width (one row per step and agent). Returns (n_steps,),
    ``inf`` at steps with no agent, 0 where footprints overlap.
    """
    out = np.full(len(ego), np.inf)
    if len(ego) == 0 or len(agents) == 0:
        return out
    step_of = {t: i for i, t in enumerate(np.round(ego["t"].to_numpy(), 6))}
    idx = np.array([step_of.get(t, -1) for t in np.round(agents["t"].to_numpy(), 6)])
    keep = idx >= 0
    idx = idx[keep]
    a = agents[keep]
    e = ego.iloc[idx]
    ego_fp = footprints(e["x"], e["y"], e["heading"], e["length"], e["width"])
    agent_fp = footprints(a["x"], a["y"], a["heading"], a["length"], a["width"])
    dist = shapely.distance(ego_fp, agent_fp)
    np.minimum.at(out, idx, dist)
    return out
