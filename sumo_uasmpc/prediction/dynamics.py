"""Integration of per-step control Gaussians through agent dynamics to position Gaussians.

The decoder of the CVAE emits, for every future step k = 0..T-1, a bivariate Gaussian over a
control u_k (mean (..., T, 2), covariance (..., T, 2, 2)); the controls of different steps are
treated as independent given the latent value (as in Trajectron++). Two models, both in the
agent frame, both with the current state known exactly:

* **single integrator** (pedestrians, bicycles): u = velocity [m/s],
  p_{k+1} = p_k + dt u_k. Linear, so the position covariance is exact:
  Sigma_{k+1} = Sigma_k + dt^2 S_k.
* **unicycle** (cars, trucks, buses, motorcycles): state s = (x, y, phi, v) [m, m, rad, m/s],
  u = (omega, a) = (heading rate [rad/s], longitudinal acceleration [m/s^2]); midpoint rule
  phi_bar = phi + omega dt / 2, v_bar = v + a dt / 2,
  x' = x + dt v_bar cos(phi_bar), y' = y + dt v_bar sin(phi_bar), phi' = phi + dt omega,
  v' = v + dt a. Means follow the nonlinear map at the mean; covariances are propagated to
  first order (EKF-style): P' = F P F^T + G S G^T with the Jacobians F = ds'/ds, G = ds'/du.

Every returned position covariance gets ``floor * I`` added, so it is symmetric positive
definite even for a zero control covariance.
"""

from __future__ import annotations

import torch

__all__ = ["control_covariance", "integrate_single_integrator", "integrate_unicycle", "unicycle_step"]


def control_covariance(log_sigma: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """2x2 covariances (..., 2, 2) from log standard deviations (..., 2) and correlations (...)
    in (-1, 1)."""
    s = torch.exp(log_sigma)
    s1, s2 = s[..., 0], s[..., 1]
    off = rho * s1 * s2
    return torch.stack([torch.stack([s1 * s1, off], -1), torch.stack([off, s2 * s2], -1)], -2)


def integrate_single_integrator(
    mu_u: torch.Tensor, cov_u: torch.Tensor, dt: float, floor: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions from velocity controls, starting at the origin.

    mu_u (..., T, 2) [m/s], cov_u (..., T, 2, 2) [m^2/s^2] -> means (..., T, 2) [m] at
    dt, ..., T dt and covariances (..., T, 2, 2) [m^2].
    """
    means = dt * torch.cumsum(mu_u, dim=-2)
    covs = (dt * dt) * torch.cumsum(cov_u, dim=-3)
    eye = torch.eye(2, dtype=mu_u.dtype, device=mu_u.device)
    return means, covs + floor * eye


def unicycle_step(state: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One midpoint step of the unicycle: state (..., 4) = (x, y, phi, v), u (..., 2) = (omega,
    a) -> next state (..., 4). Also used by the tests to push Monte-Carlo samples."""
    x, y, phi, v = state.unbind(-1)
    om, a = u.unbind(-1)
    phi_b, v_b = phi + 0.5 * dt * om, v + 0.5 * dt * a
    return torch.stack(
        [x + dt * v_b * torch.cos(phi_b), y + dt * v_b * torch.sin(phi_b), phi + dt * om, v + dt * a], -1
    )


def integrate_unicycle(
    mu_u: torch.Tensor,
    cov_u: torch.Tensor,
    phi0: torch.Tensor,
    v0: torch.Tensor,
    dt: float,
    floor: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of a unicycle starting at the origin with heading phi0 (...) [rad] and speed
    v0 (...) [m/s], driven by controls u_k ~ N(mu_u[..., k, :], cov_u[..., k, :, :]) with
    mu_u (..., T, 2) = (omega [rad/s], a [m/s^2]).

    Returns means (..., T, 2) [m] at dt, ..., T dt and first-order covariances (..., T, 2, 2).
    """
    steps = mu_u.shape[-2]
    zeros = torch.zeros_like(phi0)
    s = torch.stack([zeros, zeros, phi0, v0], -1)  # (..., 4)
    p = torch.zeros(*phi0.shape, 4, 4, dtype=mu_u.dtype, device=mu_u.device)
    eye4 = torch.eye(4, dtype=mu_u.dtype, device=mu_u.device).expand_as(p)
    means, covs = [], []
    for k in range(steps):
        u, su = mu_u[..., k, :], cov_u[..., k, :, :]
        phi, v = s[..., 2], s[..., 3]
        phi_b, v_b = phi + 0.5 * dt * u[..., 0], v + 0.5 * dt * u[..., 1]
        c, sn = torch.cos(phi_b), torch.sin(phi_b)
        # Jacobians at the mean: F = ds'/ds (identity plus the phi, v columns of x, y), G = ds'/du
        f = eye4.clone()
        f[..., 0, 2], f[..., 0, 3] = -dt * v_b * sn, dt * c
        f[..., 1, 2], f[..., 1, 3] = dt * v_b * c, dt * sn
        g = torch.zeros(*phi.shape, 4, 2, dtype=mu_u.dtype, device=mu_u.device)
        g[..., 0, 0], g[..., 0, 1] = -0.5 * dt * dt * v_b * sn, 0.5 * dt * dt * c
        g[..., 1, 0], g[..., 1, 1] = 0.5 * dt * dt * v_b * c, 0.5 * dt * dt * sn
        g[..., 2, 0], g[..., 3, 1] = dt, dt
        p = f @ p @ f.transpose(-1, -2) + g @ su @ g.transpose(-1, -2)
        s = unicycle_step(s, u, dt)
        means.append(s[..., :2])
        covs.append(p[..., :2, :2])
    eye = torch.eye(2, dtype=mu_u.dtype, device=mu_u.device)
    cov = torch.stack(covs, -3)
    cov = 0.5 * (cov + cov.transpose(-1, -2))  # exact symmetry despite rounding
    return torch.stack(means, -2), cov + floor * eye
