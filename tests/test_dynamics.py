"""Control Gaussians -> position Gaussians (``prediction.dynamics``), against Monte Carlo.

The unicycle's moments are exact for the discrete-time model, so they must match Monte-Carlo
rollouts of the same controls; a first-order (EKF) propagation, written out here as the
reference of what the code replaced, must not, when the heading noise is large.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from sumo_uasmpc.prediction.cvae import CVAE, ModelConfig, batch_to_tensors
from sumo_uasmpc.prediction.dynamics import (
    CLASS_LIMITS,
    SIGMA_MIN,
    bounded_controls,
    control_covariance,
    integrate_single_integrator,
    integrate_unicycle,
    limits_tensor,
    unicycle_step,
)
from sumo_uasmpc.types import CLASSES

torch.set_num_threads(1)
F64 = torch.float64


def _monte_carlo(mu: torch.Tensor, cov: torch.Tensor, phi0: float, v0: float, dt: float, n: int,
                 seed: int = 0) -> torch.Tensor:
    """Positions (n, T, 2) of n unicycle rollouts of controls u_k ~ N(mu[k], cov[k])."""
    gen = torch.Generator().manual_seed(seed)
    steps = mu.shape[0]
    noise = torch.randn(n, steps, 2, dtype=F64, generator=gen)
    u = mu + torch.einsum("tij,ntj->nti", torch.linalg.cholesky(cov), noise)
    s = torch.zeros(n, 4, dtype=F64)
    s[:, 2], s[:, 3] = phi0, v0
    out = []
    for k in range(steps):
        s = unicycle_step(s, u[:, k], dt)
        out.append(s[:, :2])
    return torch.stack(out, 1)


def _first_order(mu: torch.Tensor, cov: torch.Tensor, phi0: float, v0: float, dt: float) -> torch.Tensor:
    """EKF-style covariance at the last step: Jacobians of the midpoint step at the mean."""
    s = torch.tensor([0.0, 0.0, phi0, v0], dtype=F64)
    p = torch.zeros(4, 4, dtype=F64)
    for k in range(mu.shape[0]):
        om, a = mu[k]
        phi_b, v_b = s[2] + 0.5 * dt * om, s[3] + 0.5 * dt * a
        c, sn = math.cos(phi_b), math.sin(phi_b)
        f = torch.eye(4, dtype=F64)
        f[0, 2], f[0, 3], f[1, 2], f[1, 3] = -dt * v_b * sn, dt * c, dt * v_b * c, dt * sn
        g = torch.zeros(4, 2, dtype=F64)
        g[0, 0], g[0, 1] = -0.5 * dt * dt * v_b * sn, 0.5 * dt * dt * c
        g[1, 0], g[1, 1] = 0.5 * dt * dt * v_b * c, 0.5 * dt * dt * sn
        g[2, 0], g[3, 1] = dt, dt
        p = f @ p @ f.T + g @ cov[k] @ g.T
        s = unicycle_step(s, mu[k], dt)
    return p[:2, :2]


def _semi_axes(cov: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(torch.linalg.eigvalsh(cov))


def test_single_integrator_is_exact():
    mu = torch.tensor([[1.0, 0.5]]).repeat(10, 1)
    cov = control_covariance(torch.tensor([[0.3, 0.1]]).repeat(10, 1), torch.full((10,), 0.5))
    m, c = integrate_single_integrator(mu, cov, 0.3)
    assert torch.allclose(m[-1], torch.tensor([3.0, 1.5]))
    assert torch.allclose(c[-1], 10 * 0.09 * cov[0])


@pytest.mark.parametrize("phi0, v0, omega, accel, s_om, s_a, rho", [
    (0.3, 6.0, 0.2, 0.5, 0.08, 0.4, 0.3),      # a gentle turn, 3 s
    (0.0, 25.0, 0.0, 0.0, 0.35, 2.0, 0.0),     # motorway speed, the car's largest noise
    (1.0, 3.0, 0.5, -1.0, 0.3, 1.0, -0.5),     # slow, braking, turning, correlated
])
@pytest.mark.parametrize("dt", [0.3, 0.8])
def test_unicycle_moments_match_monte_carlo_at_every_step(phi0, v0, omega, accel, s_om, s_a, rho, dt):
    steps = 10
    mu = torch.stack([omega * torch.cos(torch.arange(steps, dtype=F64)), torch.full((steps,), accel, dtype=F64)], -1)
    cov = control_covariance(torch.tensor([s_om, s_a], dtype=F64).expand(steps, 2), torch.full((steps,), rho, dtype=F64))
    means, covs = integrate_unicycle(mu, cov, torch.tensor(phi0, dtype=F64), torch.tensor(v0, dtype=F64), dt)
    x = _monte_carlo(mu, cov, phi0, v0, dt, 200_000)
    for k in range(steps):
        emp_mean, emp_cov = x[:, k].mean(0), torch.cov(x[:, k].T)
        scale = torch.sqrt(torch.diagonal(emp_cov).sum())
        assert torch.linalg.vector_norm(emp_mean - means[k]) < 0.02 * scale + 1e-3, k
        rel = torch.linalg.matrix_norm(emp_cov - covs[k]) / torch.linalg.matrix_norm(emp_cov)
        assert rel < 0.02, (k, float(rel))


def test_first_order_propagation_fails_where_the_exact_moments_hold():
    """With the car's largest heading noise over 8 s, linearising cos/sin at the mean heading
    over-states the spread along the arc and puts the mean on the un-shrunk arc."""
    steps, dt, v0 = 10, 0.8, 12.0
    mu = torch.zeros(steps, 2, dtype=F64)
    cov = control_covariance(torch.tensor([0.35, 1.0], dtype=F64).expand(steps, 2), torch.zeros(steps, dtype=F64))
    means, covs = integrate_unicycle(mu, cov, torch.tensor(0.0, dtype=F64), torch.tensor(v0, dtype=F64), dt)
    x = _monte_carlo(mu, cov, 0.0, v0, dt, 200_000)[:, -1]
    emp = torch.cov(x.T)
    exact_ratio = _semi_axes(covs[-1]) / _semi_axes(emp)
    ekf_ratio = _semi_axes(_first_order(mu, cov, 0.0, v0, dt)) / _semi_axes(emp)
    assert torch.all((exact_ratio - 1).abs() < 0.02), exact_ratio
    assert torch.any((ekf_ratio - 1).abs() > 0.10), ekf_ratio  # the check can fail
    assert float(x.mean(0)[0]) < 0.9 * v0 * dt * steps  # the mean does shrink with heading noise
    assert abs(float(means[-1, 0] - x.mean(0)[0])) < 0.01 * v0 * dt * steps


def test_float32_moments_agree_with_float64_at_motorway_speed():
    steps, dt = 10, 0.8
    mu = torch.stack([torch.full((steps,), 0.02), torch.full((steps,), 0.3)], -1)
    cov = control_covariance(torch.tensor([0.01, 0.05]).expand(steps, 2), torch.full((steps,), 0.2))
    m32, c32 = integrate_unicycle(mu, cov, torch.tensor(0.1), torch.tensor(33.0), dt, floor=5e-4)
    m64, c64 = integrate_unicycle(mu.double(), cov.double(), torch.tensor(0.1, dtype=F64), torch.tensor(33.0, dtype=F64),
                                  dt, floor=5e-4)
    assert torch.allclose(m32.double(), m64, atol=1e-3)
    assert torch.allclose(c32.double(), c64, rtol=2e-3, atol=1e-5)
    assert torch.linalg.eigvalsh(c32).min() > 0


def test_controls_stay_within_each_class_limits():
    lim = limits_tensor()
    raw = torch.tensor([[-50.0, -50.0, -50.0, -50.0], [0.0, 0.0, 0.0, 0.0], [50.0, 50.0, 50.0, 50.0]])
    for i, cls in enumerate(CLASSES):
        lc = CLASS_LIMITS[cls]
        row = lim[i].expand(1, 7)
        mean, sig = bounded_controls(raw.unsqueeze(0), row, unicycle=True)
        om, a = mean[0, :, 0], mean[0, :, 1]
        assert om.abs().max() <= lc.omega_max + 1e-6 and om[1] == 0
        assert a.min() >= lc.a_min - 1e-5 and a.max() <= lc.a_max + 1e-5 and abs(float(a[1])) < 1e-5
        assert sig[0, :, 0].max() <= lc.sigma_omega_max + 1e-6 and sig[0, :, 1].max() <= lc.sigma_a_max + 1e-6
        assert sig.min() >= SIGMA_MIN - 1e-7
        assert torch.allclose(sig[0, 0], torch.full((2,), SIGMA_MIN), rtol=1e-4)  # saturated low: the bound
        _, low = bounded_controls(raw.unsqueeze(0), row, unicycle=True, sigma_min=1e-4)
        assert torch.allclose(low[0, 0], torch.full((2,), 1e-4), rtol=1e-3) and low.max() == pytest.approx(sig.max())
        dv, sv = bounded_controls(raw.unsqueeze(0), row, unicycle=False)
        assert dv.abs().max() <= lc.dv_max + 1e-6 and sv.max() <= lc.sigma_v_max + 1e-6
    # Trajectron++'s nuScenes vehicle accelerations and half its 0.7 rad/s as the yaw-rate noise for cars
    car = CLASS_LIMITS["car"]
    assert (car.a_min, car.a_max, car.sigma_omega_max) == (-5.0, 4.0, 0.35)


def _scene_batch():
    """A few agent samples of several classes at various speeds (agent frames)."""
    from sumo_uasmpc.prediction.features import SceneTracks, samples_from_tracks

    rng = np.random.default_rng(5)
    n, steps = 12, 120
    cls = np.arange(n) % 4  # car, truck, bus, motorcycle: all on the unicycle
    pos, head = np.zeros((n, steps, 2)), np.zeros((n, steps))
    for i in range(n):
        p, th, v = rng.uniform(-20, 20, 2), rng.uniform(-3, 3), rng.uniform(2.0, 25.0)
        for k in range(steps):
            pos[i, k], head[i, k] = p, th
            th += 0.01 * rng.normal()
            p = p + 0.1 * v * np.array([math.cos(th), math.sin(th)])
    probs = np.eye(len(CLASSES))[cls][:, None, :].repeat(steps, 1)
    tracks = SceneTracks(tuple(f"a{i}" for i in range(n)), pos, head, np.ones((n, steps), bool), probs, cls)
    return samples_from_tracks(tracks, 0.8, 10, steps=[30])


def test_propagation_of_the_models_own_controls_matches_monte_carlo_at_8s():
    """The long-horizon model's controls (a decoder with random weights, so that the noise
    ranges up to the class limits) give position covariances within 10 % of Monte-Carlo
    rollouts of the same controls at 8 s, for every mode of every sample."""
    batch = _scene_batch()
    torch.manual_seed(0)
    model = CVAE(ModelConfig.for_data(batch, "probs", latent_k=3)).eval()
    with torch.no_grad():
        model.dec_out.weight.normal_(0, 1.0)
        model.dec_out.bias.normal_(0, 1.0)
        t = batch_to_tensors(batch)
        x = model.encode(t)
        c = model.controls(model.decode_raw(x), t)
        means, covs = model.decode(x, t)
    assert len(c["uni_rows"]) == len(batch)
    sig_om = torch.sqrt(c["cov_u"][..., 0, 0])
    assert float(sig_om.max()) > 0.8 * CLASS_LIMITS["car"].sigma_omega_max  # near-saturated heading noise occurs
    worst = 0.0
    for b in range(len(batch)):
        for k in range(3):
            mu, cov = c["mu_u"][b, k].double(), c["cov_u"][b, k].double()
            x_mc = _monte_carlo(mu, cov, float(c["phi0"][b, k]), float(c["v0"][b, k]), 0.8, 40_000, seed=b * 3 + k)
            emp = torch.cov(x_mc[:, -1].T)
            model_cov = covs[b, k, -1].double() - model.cfg.cov_floor * torch.eye(2, dtype=F64)
            ratio = _semi_axes(model_cov) / _semi_axes(emp)
            worst = max(worst, float((ratio - 1).abs().max()))
            spread = float(torch.sqrt(torch.diagonal(emp).sum()))
            assert float(torch.linalg.vector_norm(x_mc[:, -1].mean(0) - means[b, k, -1].double())) < 0.05 * spread + 0.05
    assert worst < 0.10, worst


def test_numpy_integrators_equal_the_torch_ones():
    """Inference integrates in float64 numpy, training in torch: the same formulas, so the
    results agree to rounding (float64 vs float64), and the decoder's numpy path equals its
    torch path to float32 rounding, mixed unicycle and single-integrator samples alike."""
    rng = np.random.default_rng(1)
    b, k, steps = 5, 3, 10
    mu = torch.tensor(rng.normal(size=(b, k, steps, 2)) * [0.3, 1.0])
    sig = torch.tensor(np.abs(rng.normal(size=(b, k, steps, 2))) * [0.2, 0.8] + 0.01)
    cov = control_covariance(sig, torch.tensor(rng.uniform(-0.9, 0.9, size=(b, k, steps))))
    phi0, v0 = torch.tensor(rng.normal(size=(b, k))), torch.tensor(rng.uniform(0, 30, size=(b, k)))
    for torch_out, np_out in (
        (integrate_unicycle(mu, cov, phi0, v0, 0.8, 1e-3), integrate_unicycle(mu.numpy(), cov.numpy(), phi0.numpy(),
                                                                               v0.numpy(), 0.8, 1e-3)),
        (integrate_single_integrator(mu, cov, 0.3, 1e-3), integrate_single_integrator(mu.numpy(), cov.numpy(), 0.3, 1e-3)),
    ):
        for a, c in zip(torch_out, np_out):
            assert isinstance(c, np.ndarray)
            np.testing.assert_allclose(c, a.numpy(), rtol=1e-12, atol=1e-10)

    batch = _scene_batch()
    probs = batch.node_probs.copy()
    probs[::2, -1] = np.eye(len(CLASSES))[CLASSES.index("pedestrian")]  # half on the single integrator
    batch = dataclasses.replace(batch, node_probs=probs)
    torch.manual_seed(0)
    model = CVAE(ModelConfig.for_data(batch, "probs", latent_k=4)).eval()
    with torch.no_grad():
        model.dec_out.weight.normal_(0, 0.5)
        t = batch_to_tensors(batch)
        x = model.encode(t)
        idx = torch.tensor([[2, 0]] * len(batch))
        m_t, c_t = model.decode(x, t, idx)
        m_n, c_n = model.decode_numpy(x, t, idx)
    c = model.controls(model.decode_raw(x, idx), t)
    assert len(c["uni_rows"]) and len(c["si_rows"])
    np.testing.assert_allclose(m_n, m_t.double().numpy(), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(c_n, c_t.double().numpy(), rtol=1e-3, atol=1e-4)
