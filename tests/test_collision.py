"""The closed-form keep-out margin against brute force and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.stats import chi2

from sumo_uasmpc.planning.collision import (
    chi2_radius,
    in_collision,
    inv_sqrt_2x2,
    keepout_margin,
    keepout_margins,
    overlap_half_extents,
    signed_keepout_margins,
)


def random_cov(rng: np.random.Generator, max_ratio: float = 1e4) -> np.ndarray:
    """A rotated covariance with eigenvalues spanning up to ``max_ratio`` (very anisotropic)."""
    th = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    lam1 = 10 ** rng.uniform(-2, 1)
    lam2 = lam1 / 10 ** rng.uniform(0, np.log10(max_ratio))
    return rot @ np.diag([lam1, lam2]) @ rot.T


def brute_force_dist(x, mu, cov, half) -> float:
    """min_{|s|<=1} ||V s - z|| by a bounded least-squares solver (independent of the closed form)."""
    s_mat = inv_sqrt_2x2(cov)
    v = s_mat @ np.diag(half)
    z = s_mat @ (x - mu)
    res = lsq_linear(v, z, bounds=(-1.0, 1.0), tol=1e-12, lsmr_tol="auto", method="bvls")
    return float(np.linalg.norm(v @ res.x - z))


def test_inv_sqrt_is_symmetric_inverse_square_root():
    rng = np.random.default_rng(0)
    covs = np.stack([random_cov(rng, 1e6) for _ in range(200)])
    s = inv_sqrt_2x2(covs)
    assert np.allclose(s, np.swapaxes(s, -1, -2))
    eye = np.einsum("nab,nbc,ncd->nad", s, covs, s)
    assert np.allclose(eye, np.eye(2), atol=1e-8)
    assert np.all(np.linalg.eigvalsh(s) > 0)
    with pytest.raises(ValueError):
        inv_sqrt_2x2(np.array([[1.0, 2.0], [2.0, 1.0]]))


def test_chi2_radius():
    for p in (0.5, 0.9, 0.95, 0.99):
        assert chi2_radius(p) == pytest.approx(np.sqrt(chi2.ppf(p, 2)))
        assert chi2_radius(p) == pytest.approx(np.sqrt(-2 * np.log(1 - p)))
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError):
            chi2_radius(bad)


def test_overlap_half_extents():
    assert overlap_half_extents(5, 2, 4, 1.8, 0.0) == pytest.approx((4.5, 1.9))
    assert overlap_half_extents(5, 2, 4, 1.8, np.pi / 2) == pytest.approx((2.5 + 0.9, 1.0 + 2.0))
    assert overlap_half_extents(5, 2, 4, 1.8, np.pi) == pytest.approx((4.5, 1.9))
    r1, r2 = overlap_half_extents(5, 2, 4, 2, np.pi / 4)
    assert r1 == pytest.approx(2.5 + 3 * np.sqrt(0.5)) and r2 == pytest.approx(1 + 3 * np.sqrt(0.5))


def _case(rng, kind):
    cov = random_cov(rng)
    half = rng.uniform(0.3, 5.0, size=2)
    mu = rng.normal(0, 3, size=2)
    if kind == "far":
        x = mu + rng.normal(0, 10, size=2)
    elif kind == "near":
        x = mu + half * rng.uniform(-1.5, 1.5, size=2)
    elif kind == "inside":
        x = mu + half * rng.uniform(-1, 1, size=2)
    elif kind == "edge":  # exactly on an edge of R
        r = rng.uniform(-1, 1, size=2)
        r[rng.integers(2)] = rng.choice([-1.0, 1.0])
        x = mu + half * r
    else:  # near a corner, slightly outside
        x = mu + half * rng.choice([-1.0, 1.0], size=2) * (1 + 10 ** rng.uniform(-6, -1, size=2))
    return x, mu, cov, half


@pytest.mark.parametrize("kind", ["far", "near", "inside", "edge", "corner"])
def test_closed_form_equals_brute_force(kind):
    rng = np.random.default_rng(hash(kind) % 2**32)
    n = 300
    cases = [_case(rng, kind) for _ in range(n)]
    x, mu, cov, half = (np.stack(c) for c in zip(*cases))
    closed = keepout_margins(x, mu, cov, half, 0.95) + chi2_radius(0.95)
    for k in range(n):
        ref = brute_force_dist(x[k], mu[k], cov[k], half[k])
        assert closed[k] == pytest.approx(ref, abs=1e-6 * max(1.0, ref)), (kind, k)
        single = keepout_margin(x[k], mu[k], cov[k], half[k], 0.95) + chi2_radius(0.95)
        assert single == pytest.approx(closed[k], abs=1e-12)
    if kind == "inside":
        assert np.all(closed == 0.0)
    if kind in ("inside", "edge"):
        assert np.all(keepout_margins(x, mu, cov, half, 0.95) < 0)


def test_signed_margin_matches_outside_and_is_negative_inside():
    rng = np.random.default_rng(3)
    cases = [_case(rng, k) for k in ["near", "inside", "far", "corner"] * 100]
    x, mu, cov, half = (np.stack(c) for c in zip(*cases))
    m = keepout_margins(x, mu, cov, half, 0.9)
    sm = signed_keepout_margins(x, mu, cov, half, 0.9)
    outside = ~in_collision(x, mu, half)
    assert outside.sum() > 100 and (~outside).sum() > 100
    assert np.allclose(sm[outside], m[outside], atol=1e-12)
    assert np.all(sm[~outside] <= m[~outside]) and np.all(sm < 0) == np.all(m < 0)
    # inside, minus the signed distance is the distance (in z) to the boundary of B: compare with
    # a dense sampling of the parallelogram's boundary
    t = np.linspace(-1, 1, 4001)
    for k in np.flatnonzero(~outside)[:60]:
        s_mat = inv_sqrt_2x2(cov[k])
        v1, v2 = s_mat[:, 0] * half[k, 0], s_mat[:, 1] * half[k, 1]
        z = s_mat @ (x[k] - mu[k])
        edges = np.concatenate(
            [sg * v1 + t[:, None] * v2 for sg in (-1, 1)] + [sg * v2 + t[:, None] * v1 for sg in (-1, 1)]
        )
        brute = np.min(np.linalg.norm(edges - z, axis=1))
        step = max(np.linalg.norm(v1), np.linalg.norm(v2)) / 2000
        assert -(sm[k] + chi2_radius(0.9)) == pytest.approx(brute, abs=step)


def _boundary_point(mu, cov, half, p, direction):
    """Bisection along a ray from mu to the point where the margin is 0 (the keep-out boundary)."""
    lo, hi = 0.0, 1.0
    while keepout_margin(mu + hi * direction, mu, cov, half, p) < 0:
        hi *= 2
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if keepout_margin(mu + mid * direction, mu, cov, half, p) < 0:
            lo = mid
        else:
            hi = mid
    return mu + hi * direction


@pytest.mark.parametrize("p", [0.5, 0.8, 0.95])
def test_monte_carlo_collision_frequency_on_boundary(p):
    rng = np.random.default_rng(int(p * 100))
    n_samples = 40_000
    for _ in range(12):
        cov = random_cov(rng, 1e3)
        half = rng.uniform(0.3, 3.0, size=2)
        mu = np.zeros(2)
        ang = rng.uniform(0, 2 * np.pi)
        x = _boundary_point(mu, cov, half, p, np.array([np.cos(ang), np.sin(ang)]))
        assert abs(keepout_margin(x, mu, cov, half, p)) < 1e-9
        o = rng.multivariate_normal(mu, cov, size=n_samples)
        freq = in_collision(x, o, half).mean()
        se = np.sqrt((1 - p) * p / n_samples)
        assert freq <= (1 - p) + 4 * se, (freq, p)
        # just inside the boundary the margin is negative, and at the mean it is -sqrt(beta)
        assert keepout_margin(mu + 0.999 * (x - mu), mu, cov, half, p) < 0
        assert keepout_margin(mu, mu, cov, half, p) == pytest.approx(-chi2_radius(p))


def test_keepout_is_minimal_for_a_point_rectangle():
    """With a tiny rectangle the keep-out is the chi2 ellipse, so the bound is attained: the
    probability that o lies in the ellipse through x is exactly p (no over-approximation)."""
    rng = np.random.default_rng(7)
    cov = random_cov(rng, 100)
    half = np.array([1e-9, 1e-9])
    x = _boundary_point(np.zeros(2), cov, half, 0.9, np.array([0.6, 0.8]))
    maha2 = x @ np.linalg.solve(cov, x)
    assert chi2.cdf(maha2, 2) == pytest.approx(0.9, abs=1e-6)
