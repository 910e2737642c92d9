"""Exact chance-constrained keep-out geometry of UA-SMPC (paper section III-D), numpy only.

The ego centre ``x`` and a neighbour centre ``o ~ N(mu, Sigma)`` collide iff ``x - o`` lies in
the overlap rectangle ``R = {r : |r_1| <= R_1, |r_2| <= R_2}`` (Minkowski sum of the two half-size
rectangles, axis-aligned in the planner frame). With ``beta = chi2.ppf(p, df=2)`` the ellipse
``E = {y : (y - mu)' Sigma^-1 (y - mu) <= beta}`` holds ``o`` with probability ``p``, and the
minimal keep-out region guaranteeing ``Pr(no collision) >= p`` is ``E (+) R``. In Mahalanobis
coordinates ``z = S (x - mu)``, ``S = Sigma^{-1/2}``, that is::

    dist_2(z, B) >= sqrt(beta),   B = S R = {s_1 v_1 + s_2 v_2 : |s| <= 1},
    v_1 = S [R_1, 0]',  v_2 = S [0, R_2]'.

We use the **symmetric** inverse square root ``S`` (the unique SPD matrix with ``S S = Sigma^-1``).
Any other factor ``L`` with ``L' L = Sigma^-1`` equals ``Q S`` for an orthogonal ``Q``, which
rotates ``z`` and ``B`` together, so the distance (and the constraint) does not depend on the
choice; the symmetric one is cheap in closed form and well conditioned.

The distance is computed in closed form: ``z`` is inside ``B`` iff ``V^-1 z = (d_1/R_1, d_2/R_2)``
(``d = x - mu``) is in the unit box; otherwise it is the minimum over the four edges of the
distance to a segment (clipped projection), which covers the four corners as segment ends.

``signed_keepout_margin`` extends the distance inside ``B`` by minus the distance to its
boundary. It is what the CasADi planner constrains (it gives the solver a non-zero gradient out
of an infeasible region); outside ``B`` it equals ``keepout_margin`` exactly, inside ``B`` both are
negative, so the two constraints ``>= 0`` have the same feasible set.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

__all__ = [
    "chi2_radius",
    "inv_sqrt_2x2",
    "overlap_half_extents",
    "overlap_half_extents_array",
    "rotate_inv_sqrt",
    "keepout_margin",
    "keepout_margins",
    "signed_keepout_margins",
    "factored_keepout_margins",
    "in_collision",
]


def chi2_radius(p: float) -> float:
    """``sqrt(beta)`` with ``beta = chi2.ppf(p, df=2) = -2 log(1 - p)`` (the chi-square
    distribution with 2 degrees of freedom is exponential with mean 2, so its quantile has this
    closed form; computed without scipy, it costs a microsecond)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    return math.sqrt(-2.0 * math.log1p(-p))


def inv_sqrt_2x2(cov: np.ndarray) -> np.ndarray:
    """Symmetric inverse square root of SPD 2x2 matrices.

    cov: (..., 2, 2) [m^2], symmetric positive definite. Returns (..., 2, 2) [1/m] ``S`` with
    ``S = S'`` and ``S @ S = inv(cov)``. Closed form: for SPD ``M``,
    ``sqrt(M) = (M + sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M))``, applied to ``M = inv(cov)``.
    """
    cov = np.asarray(cov, dtype=float)
    a, b, d = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    det = a * d - b * b
    if (a <= 0).any() or (det <= 0).any():
        raise ValueError("inv_sqrt_2x2: covariance is not positive definite")
    # M = inv(cov) = [[d, -b], [-b, a]] / det
    ma, mb, md = d / det, -b / det, a / det
    sdet = np.sqrt(1.0 / det)  # sqrt(det M)
    t = np.sqrt(ma + md + 2.0 * sdet)
    out = np.empty(cov.shape[:-2] + (2, 2))
    out[..., 0, 0] = (ma + sdet) / t
    out[..., 1, 1] = (md + sdet) / t
    out[..., 0, 1] = out[..., 1, 0] = mb / t
    return out


def overlap_half_extents(
    ego_len: float, ego_wid: float, agent_len: float, agent_wid: float, rel_heading: float
) -> tuple[float, float]:
    """Half-extents (R_1, R_2) [m] of the centre-to-centre overlap rectangle in the ego frame.

    The paper models both vehicles as axis-aligned rectangles. We keep the ego rectangle
    (length along its heading) and replace the agent's footprint, rotated by ``rel_heading``
    [rad] (agent heading minus ego heading), by its axis-aligned bounding box in the ego
    frame: R_1 = ego_len/2 + |cos|L/2 + |sin|W/2, R_2 = ego_wid/2 + |sin|L/2 + |cos|W/2.
    This is our axis-aligned approximation of the paper's rectangles; it contains the true
    Minkowski sum of the two oriented rectangles, so it errs on the safe side.
    """
    c, s = abs(np.cos(rel_heading)), abs(np.sin(rel_heading))
    r1 = 0.5 * ego_len + 0.5 * (c * agent_len + s * agent_wid)
    r2 = 0.5 * ego_wid + 0.5 * (s * agent_len + c * agent_wid)
    return float(r1), float(r2)


def overlap_half_extents_array(ego_len: float, ego_wid: float, agent_len, agent_wid, rel_heading) -> np.ndarray:
    """``overlap_half_extents`` vectorised over agents and steps: agent_len, agent_wid,
    rel_heading broadcast to a shape S; returns (*S, 2) [m]."""
    c, s = np.abs(np.cos(rel_heading)), np.abs(np.sin(rel_heading))
    L, W = np.asarray(agent_len, float), np.asarray(agent_wid, float)
    along, across = 0.5 * ego_len + 0.5 * (c * L + s * W), 0.5 * ego_wid + 0.5 * (s * L + c * W)
    out = np.empty(np.shape(along) + (2,))  # along and across have the same broadcast shape
    out[..., 0], out[..., 1] = along, across
    return out


def rotate_inv_sqrt(s3: np.ndarray, cos: np.ndarray, sin: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """(s11, s12, s22) of R' S R for S given as s3 (..., 3) and R the rotation by the angle
    whose (cos, sin) are given (broadcast): the inverse square root of R' Sigma R, i.e. of the
    covariance seen in a frame rotated by that angle. Written into ``out`` (..., 3) if given."""
    a, b, d = s3[..., 0], s3[..., 1], s3[..., 2]
    cc, ss, cs = cos * cos, sin * sin, cos * sin
    parts = (a * cc + 2 * b * cs + d * ss, (d - a) * cs + b * (cc - ss), a * ss - 2 * b * cs + d * cc)
    if out is None:
        return np.stack(parts, -1)
    out[..., 0], out[..., 1], out[..., 2] = parts
    return out


def _segment_dist(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distance from w (..., 2) to the segment {t v : |t| <= 1}, v (..., 2)."""
    t = np.clip(np.sum(w * v, axis=-1) / np.sum(v * v, axis=-1), -1.0, 1.0)
    return np.linalg.norm(w - t[..., None] * v, axis=-1)


def _dist_parts(x, mean, s_mat, half_extents):
    """Return (inside (...,) bool, outside distance (...,), inside signed depth (...,)) for
    ``s_mat`` (..., 2, 2) the symmetric Sigma^{-1/2}."""
    x, mean = np.asarray(x, float), np.asarray(mean, float)
    half = np.broadcast_to(np.asarray(half_extents, float), np.broadcast_shapes(x.shape, mean.shape))
    d = x - mean
    z = np.einsum("...ab,...b->...a", s_mat, d)
    v1 = s_mat[..., :, 0] * half[..., 0:1]
    v2 = s_mat[..., :, 1] * half[..., 1:2]
    s = d / half  # V^-1 z, coordinates of z in the (v1, v2) basis
    inside = np.all(np.abs(s) <= 1.0, axis=-1)
    dist = np.minimum.reduce(
        [_segment_dist(z - v1, v2), _segment_dist(z + v1, v2), _segment_dist(z - v2, v1), _segment_dist(z + v2, v1)]
    )
    det_v = np.abs(v1[..., 0] * v2[..., 1] - v1[..., 1] * v2[..., 0])
    # distance from z to the line s_1 = +-1 is (|s_1| - 1) * |det V| / |v_2| (negative inside)
    depth = np.maximum(
        (np.abs(s[..., 0]) - 1.0) * det_v / np.linalg.norm(v2, axis=-1),
        (np.abs(s[..., 1]) - 1.0) * det_v / np.linalg.norm(v1, axis=-1),
    )
    return inside, dist, depth


def factored_keepout_margins(x, mean, inv_sqrt, half_extents, radius: float, signed: bool = False) -> np.ndarray:
    """``keepout_margins`` (or, with ``signed``, ``signed_keepout_margins``) from a precomputed
    ``inv_sqrt`` (..., 2, 2) = ``inv_sqrt_2x2(cov)`` and ``radius = chi2_radius(p)``: the same
    numbers, for callers that evaluate many plans against the same predictions."""
    inside, dist, depth = _dist_parts(x, mean, inv_sqrt, half_extents)
    return np.where(inside, depth if signed else 0.0, dist) - radius


def keepout_margins(x, mean, cov, half_extents, p: float) -> np.ndarray:
    """Vectorised ``keepout_margin``: x (..., 2) [m], mean (..., 2) [m], cov (..., 2, 2) [m^2],
    half_extents (..., 2) [m] (broadcast). Returns (...,) ``dist_2(z, B) - sqrt(beta)``
    (dimensionless, Mahalanobis units); >= 0 means the chance constraint holds."""
    return factored_keepout_margins(x, mean, inv_sqrt_2x2(cov), half_extents, chi2_radius(p))


def signed_keepout_margins(x, mean, cov, half_extents, p: float) -> np.ndarray:
    """Like ``keepout_margins`` but with the signed distance to ``B`` (negative depth inside).
    Equal to ``keepout_margins`` wherever ``x - mean`` is outside the overlap rectangle."""
    return factored_keepout_margins(x, mean, inv_sqrt_2x2(cov), half_extents, chi2_radius(p), signed=True)


def keepout_margin(x, mean, cov, half_extents, p: float) -> float:
    """``dist_2(Sigma^{-1/2}(x - mu), Sigma^{-1/2} R) - sqrt(chi2.ppf(p, 2))`` for one point.

    x, mean: (2,) [m]; cov: (2, 2) [m^2] SPD; half_extents: (R_1, R_2) [m]; p in (0, 1).
    Returns the margin in Mahalanobis units: >= 0 iff ``x`` is outside the minimal keep-out
    region ``E (+) R``, which guarantees ``Pr(no collision) >= p``; negative inside it
    (``-sqrt(beta)`` when ``x - mean`` is inside ``R`` itself).
    """
    return float(keepout_margins(np.asarray(x), np.asarray(mean), np.asarray(cov), np.asarray(half_extents), p))


def in_collision(x, o, half_extents) -> np.ndarray:
    """True where centres x (..., 2) and o (..., 2) [m] overlap: |x - o| <= R componentwise."""
    return np.all(np.abs(np.asarray(x) - np.asarray(o)) <= np.asarray(half_extents), axis=-1)
