"""Per-step control Gaussians -> position Gaussians, through each class's agent dynamics.

The CVAE's decoder emits, for every future step k = 0..T-1 and latent value, a bivariate
Gaussian over a control u_k; controls of different steps are independent given the latent
value (as in Trajectron++). Both models start at the origin of the agent frame with the
current heading and speed known exactly.

* **Single integrator** (pedestrians, bicycles): u = velocity (vx, vy) [m/s],
  p_{k+1} = p_k + dt u_k. Linear, so means and covariances are exact:
  Sigma_{k+1} = Sigma_k + dt^2 S_k.
* **Unicycle** (cars, trucks, buses, motorcycles): u = (omega [rad/s], a [m/s^2]), midpoint
  rule phi_bar_k = phi_k + dt omega_k / 2, v_bar_k = v_k + dt a_k / 2,
  x_{k+1} = x_k + dt v_bar_k cos(phi_bar_k), y_{k+1} = y_k + dt v_bar_k sin(phi_bar_k),
  phi_{k+1} = phi_k + dt omega_k, v_{k+1} = v_k + dt a_k.
  The midpoint heading and speed of every step are *linear* in the Gaussian controls, so they
  are jointly Gaussian, and the position is a sum of terms v_bar_k exp(i phi_bar_k). For a
  Gaussian vector, E[v_j v_k exp(i psi)] has a closed form (the characteristic function,
  with the speeds' means shifted by i Cov(v, psi)), so :func:`integrate_unicycle` returns
  the **exact** mean and covariance of the position distribution of this discrete-time model,
  which is then approximated by the Gaussian with those moments. A first-order (EKF)
  propagation instead linearises cos and sin at the mean heading: with a heading spread of
  tenths of a radian it over-states the spread along the arc (1.6-2.4x at 8 s for saturated
  heading noise) and keeps the mean on the un-shrunk arc. ``tests/test_dynamics.py`` checks
  the moments against Monte-Carlo rollouts of the same controls.

Every returned position covariance gets ``floor * I`` added, so it is symmetric positive
definite even for a zero control covariance.

Control bounds (:class:`ControlLimits`, physical units per class): the decoder's raw outputs
are squashed into them (:func:`bounded_controls`), so no mode can carry a yaw-rate or
acceleration noise no road user has. The defaults (:data:`CLASS_LIMITS`) follow Trajectron++'s
nuScenes vehicle limits (a in [-5, 4] m/s^2, yaw-rate noise <= 0.7 / 2 rad/s) for cars, the yaw
rates measured in the SUMO dataset and the SUMO vTypes of ``sumo_uasmpc.scenarios`` for the rest
(see ``docs/learned_predictors.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from sumo_uasmpc.types import CLASSES

__all__ = ["CLASS_LIMITS", "LEGACY_SIGMA_MIN", "SIGMA_MIN", "ControlLimits", "bounded_controls", "control_covariance",
           "integrate_single_integrator", "integrate_unicycle", "limits_tensor", "unicycle_step"]


@dataclass(frozen=True)
class ControlLimits:
    """Bounds of one class's per-step controls (means and standard deviations).

    Unicycle classes: |omega| mean <= omega_max [rad/s], sigma_omega <= sigma_omega_max
    [rad/s]; a mean in [a_min, a_max] [m/s^2], sigma_a <= sigma_a_max [m/s^2].
    Single-integrator classes: each velocity component's mean within dv_max [m/s] of the
    current velocity, sigma_v <= sigma_v_max [m/s]. Unused fields are ignored.
    """

    omega_max: float = 1.0
    sigma_omega_max: float = 0.35
    a_min: float = -5.0
    a_max: float = 4.0
    sigma_a_max: float = 2.0
    dv_max: float = 2.0
    sigma_v_max: float = 1.0

    def __post_init__(self) -> None:
        if not (self.omega_max > 0 and self.sigma_omega_max > SIGMA_MIN and self.a_min < 0 < self.a_max
                and self.sigma_a_max > SIGMA_MIN and self.dv_max > 0 and self.sigma_v_max > SIGMA_MIN):
            raise ValueError(f"ControlLimits: bounds must be positive and a_min < 0 < a_max, got {self}")


#: Default smallest control standard deviation [rad/s, m/s^2 or m/s] (``ModelConfig.control_sigma_min``):
#: keeps every control covariance positive definite and bounds the log-likelihood's curvature.
#: It is also the spread of a stopped road user's forecast: independent per-step accelerations
#: of sd sigma_a put sigma_a dt^2 sqrt(sum_{m<n} (m + 1/2)^2) of position spread on a standing
#: car after n steps (16 mm at 3 s and 12 cm at 8 s for the former 0.01, where the median
#: error of a stopped car's forecast at 3 s is 1.6 mm), so it must lie below what the data's
#: standing agents need (docs/learned_predictors.md, "The control-noise floor").
SIGMA_MIN: float = 1e-3

#: The bound of the checkpoints trained before ``ModelConfig.control_sigma_min`` existed.
LEGACY_SIGMA_MIN: float = 0.01

#: Per class (``types.CLASSES``). The mean yaw-rate bounds cover the 99th percentile of the yaw
#: rates in the SUMO dataset (0.3 s steps, speed > 2 m/s: car 0.90, truck 0.64, bus 0.69,
#: motorcycle 1.08 rad/s; SUMO's junction turns are tighter than nuScenes driving, so the car
#: bound is 1.0 rad/s where Trajectron++'s nuScenes config has 0.7); the yaw-rate noise bound is
#: Trajectron++'s 0.7 rad/s / 2 for cars. Accelerations: Trajectron++'s [-5, 4] m/s^2 for cars,
#: the SUMO vTypes' accel/decel for the others (trucks and buses 1.2-1.3 / 4, motorcycles 4 / 7).
#: Bicycles (top speed 5.5 m/s) and pedestrians (1.3 m/s) are single integrators.
CLASS_LIMITS: dict[str, ControlLimits] = {
    "car": ControlLimits(omega_max=1.0, sigma_omega_max=0.35, a_min=-5.0, a_max=4.0, sigma_a_max=2.0),
    "truck": ControlLimits(omega_max=0.8, sigma_omega_max=0.25, a_min=-4.5, a_max=2.0, sigma_a_max=1.5),
    "bus": ControlLimits(omega_max=0.8, sigma_omega_max=0.25, a_min=-4.5, a_max=2.0, sigma_a_max=1.5),
    "motorcycle": ControlLimits(omega_max=1.2, sigma_omega_max=0.45, a_min=-7.0, a_max=5.0, sigma_a_max=2.5),
    "bicycle": ControlLimits(dv_max=3.0, sigma_v_max=1.5),
    "pedestrian": ControlLimits(dv_max=1.5, sigma_v_max=0.75),
}

#: Columns of :func:`limits_tensor`.
_LIMIT_FIELDS: tuple[str, ...] = ("omega_max", "sigma_omega_max", "a_min", "a_max", "sigma_a_max", "dv_max",
                                  "sigma_v_max")


def limits_tensor(limits: dict[str, ControlLimits] = CLASS_LIMITS) -> torch.Tensor:
    """(C, 7) float tensor of the limits in ``CLASSES`` order (columns ``_LIMIT_FIELDS``)."""
    return torch.tensor([[getattr(limits[c], f) for f in _LIMIT_FIELDS] for c in CLASSES], dtype=torch.float32)


class _Numpy:
    """The few operations of the control bounds and integrators whose torch and numpy
    spellings differ (numpy: float64 inference, where per-call overhead, not arithmetic, is
    the cost)."""

    @staticmethod
    def polar(r, phi):
        return r * np.exp(1j * phi)

    @staticmethod
    def complex(re, im):
        return re + 1j * im

    @staticmethod
    def eye_like(x):
        return np.eye(2, dtype=x.dtype)

    @staticmethod
    def sigmoid(x):
        return 1.0 / (1.0 + np.exp(-x))


class _Torch:
    polar = staticmethod(torch.polar)
    complex = staticmethod(torch.complex)
    sigmoid = staticmethod(torch.sigmoid)

    @staticmethod
    def eye_like(x):
        return torch.eye(2, dtype=x.dtype, device=x.device)


def _backend(x):
    """(array module, its _Numpy/_Torch helpers) of x: a numpy array or a torch tensor."""
    return (np, _Numpy) if isinstance(x, np.ndarray) else (torch, _Torch)


def _bounded_sigma(raw, sigma_max, sigma_min):
    return sigma_min + (sigma_max - sigma_min) * _backend(raw)[1].sigmoid(raw)


def bounded_controls(raw, lim, unicycle: bool, sigma_min: float = SIGMA_MIN):
    """Control means and standard deviations within a class's limits.

    raw (..., T, 4): unconstrained (mean_1, mean_2, sigma_1, sigma_2) outputs; lim (..., 7)
    the sample's class row of :func:`limits_tensor` (broadcast over T). Returns mean (..., T, 2)
    and sigma (..., T, 2): unicycle (omega [rad/s], a [m/s^2]) with omega = omega_max tanh(.),
    a in [a_min, a_max] through a sigmoid shifted so that a raw 0 gives a = 0; single
    integrator: the velocity *change* (dv_max tanh(.)) [m/s] to add to the current velocity.
    Every sigma lies in (sigma_min, the class's sigma bound). A raw output of 0 is "keep the
    current velocity" with about half the largest noise. Torch tensors or numpy arrays (both
    arguments of one kind), the same kind out.
    """
    xp, ops = _backend(raw)
    lim = lim[..., None, :]  # (..., 1, 7)
    if unicycle:
        om = lim[..., 0] * xp.tanh(raw[..., 0])
        a_lo, a_hi = lim[..., 2], lim[..., 3]
        shift = xp.log(-a_lo / a_hi)  # sigmoid(0 + shift) = -a_lo / (a_hi - a_lo), i.e. a = 0
        a = a_lo + (a_hi - a_lo) * ops.sigmoid(raw[..., 1] + shift)
        mean = xp.stack([om, a], -1)
        sigma = xp.stack([_bounded_sigma(raw[..., 2], lim[..., 1], sigma_min),
                          _bounded_sigma(raw[..., 3], lim[..., 4], sigma_min)], -1)
    else:
        mean = lim[..., 5:6] * xp.tanh(raw[..., 0:2])
        sigma = _bounded_sigma(raw[..., 2:4], lim[..., 6:7], sigma_min)
    return mean, sigma


def control_covariance(sigma, rho):
    """2x2 covariances (..., 2, 2) from standard deviations (..., 2) and correlations (...)
    in (-1, 1) (torch or numpy)."""
    xp = _backend(sigma)[0]
    s1, s2 = sigma[..., 0], sigma[..., 1]
    off = rho * s1 * s2
    return xp.stack([xp.stack([s1 * s1, off], -1), xp.stack([off, s2 * s2], -1)], -2)


def integrate_single_integrator(mu_u, cov_u, dt: float, floor: float = 0.0):
    """Positions from velocity controls, starting at the origin.

    mu_u (..., T, 2) [m/s], cov_u (..., T, 2, 2) [m^2/s^2] -> means (..., T, 2) [m] at
    dt, ..., T dt and covariances (..., T, 2, 2) [m^2]. Torch tensors (training, autograd) or
    numpy arrays (inference) in, the same kind out.
    """
    xp, ops = _backend(mu_u)
    means = dt * xp.cumsum(mu_u, -2)
    covs = (dt * dt) * xp.cumsum(cov_u, -3)
    return means, covs + floor * ops.eye_like(mu_u)


def unicycle_step(state: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One midpoint step of the unicycle: state (..., 4) = (x, y, phi, v), u (..., 2) = (omega,
    a) -> next state (..., 4). Used by the tests to roll out Monte-Carlo samples."""
    x, y, phi, v = state.unbind(-1)
    om, a = u.unbind(-1)
    phi_b, v_b = phi + 0.5 * dt * om, v + 0.5 * dt * a
    return torch.stack(
        [x + dt * v_b * torch.cos(phi_b), y + dt * v_b * torch.sin(phi_b), phi + dt * om, v + dt * a], -1
    )


def _exclusive_cumsum(xp, a):
    """sum_{i<k} a_i along the last axis."""
    return xp.cumsum(a, -1) - a


def _triangle(xp, a, b):
    """sum over j < k <= n of a_j b_k, for n = 0..T-1 -> (..., T), in O(T)."""
    return xp.cumsum(b * _exclusive_cumsum(xp, a), -1)


def integrate_unicycle(mu_u, cov_u, phi0, v0, dt: float, floor: float = 0.0):
    """Exact position moments of a unicycle starting at the origin with heading phi0 (...)
    [rad] and speed v0 (...) [m/s], driven by independent controls u_k ~ N(mu_u[..., k, :],
    cov_u[..., k, :, :]), mu_u (..., T, 2) = (omega [rad/s], a [m/s^2]).

    Returns means (..., T, 2) [m] at dt, ..., T dt and covariances (..., T, 2, 2) [m^2] (plus
    ``floor`` I). Vectorised, O(T) per trajectory. Torch tensors (training, autograd) or numpy
    arrays (inference: float64, a fraction of torch's per-operation overhead) in, the same out.

    Derivation. phi_bar_k = phi0 + dt (sum_{i<k} omega_i + omega_k / 2) and v_bar_k likewise
    are jointly Gaussian; for j < k their covariances depend on j only:
    Cov(phi_bar_j, phi_bar_k) = dt^2 (sum_{i<j} S_i + S_j / 2) =: F_j (the diagonal has S_j / 4),
    and the same for Cov(v_bar_j, v_bar_k) and Cov(v_bar_j, phi_bar_k). With the complex
    w_k = v_bar_k exp(i phi_bar_k), z_n = dt sum_{k<n} w_k; the tilted-Gaussian identity
    E[v_j v_k e^{i psi}] = E[e^{i psi}] ((m_j + i Cov(v_j, psi)) (m_k + i Cov(v_k, psi)) +
    Cov(v_j, v_k)) gives every pair term, and because F depends on j alone each off-diagonal
    pair term is a short sum of products a_j b_k, summed over j < k < n by prefix sums
    (:func:`_triangle`). The ``expm1`` forms avoid subtracting large, nearly equal numbers.
    """
    xp, ops = _backend(mu_u)
    dt2 = dt * dt

    def midpoint(x0, rate):  # mean of a midpoint quantity
        return x0[..., None] + dt * (_exclusive_cumsum(xp, rate) + 0.5 * rate)

    def pair_cov(s):  # (F_j for j < k, diagonal)
        e = _exclusive_cumsum(xp, s)
        return dt2 * (e + 0.5 * s), dt2 * (e + 0.25 * s)

    m_phi, m_v = midpoint(phi0, mu_u[..., 0]), midpoint(v0, mu_u[..., 1])  # (..., T)
    fp, dp = pair_cov(cov_u[..., 0, 0])  # heading
    fv, dv = pair_cov(cov_u[..., 1, 1])  # speed
    fx, dx = pair_cov(cov_u[..., 0, 1])  # speed x heading
    u = ops.polar(xp.exp(-0.5 * dp), m_phi)  # E[e^{i phi_bar_k}]
    mw = ops.complex(m_v, dx) * u  # E[w_k]
    means_c = dt * xp.cumsum(mw, -1)

    # diagonal pair terms: Var-like E|w - Ew|^2 (real) and E[(w - Ew)^2]
    p_diag = xp.expm1(dp) * (mw.real ** 2 + mw.imag ** 2) + dv - dx * dx
    q_diag = xp.expm1(-dp) * mw * mw + xp.exp(-dp) * u * u * ops.complex(dv - 3.0 * dx * dx, 2.0 * dx * m_v)
    # off-diagonal j < k: P_jk = E[w_j conj w_k] - E[w_j] conj E[w_k], Q_jk = E[w_j w_k] - E[w_j] E[w_k]
    e_f, e_nf = xp.exp(fp), xp.exp(-fp)
    fx_u = fx * u
    tri_p = (_triangle(xp, xp.expm1(fp) * mw, mw.conj())
             + _triangle(xp, e_f * u * ops.complex(fv - fx * dx + fx * fx, fx * m_v), u.conj())
             - _triangle(xp, e_f * fx_u, u.conj() * ops.complex(dx, m_v)))
    tri_q = (_triangle(xp, xp.expm1(-fp) * mw, mw)
             + _triangle(xp, e_nf * u * ops.complex(fv - fx * dx - fx * fx, fx * m_v), u)
             - _triangle(xp, e_nf * fx_u, u * ops.complex(dx, -m_v)))
    p_n = dt2 * (xp.cumsum(p_diag, -1) + 2.0 * tri_p.real)  # E|z - Ez|^2
    q_n = dt2 * (xp.cumsum(q_diag, -1) + 2.0 * tri_q)  # E[(z - Ez)^2]
    var_x = 0.5 * (p_n + q_n.real)
    var_y = 0.5 * (p_n - q_n.real)
    cov_xy = 0.5 * q_n.imag
    covs = xp.stack([xp.stack([var_x, cov_xy], -1), xp.stack([cov_xy, var_y], -1)], -2)
    means = xp.stack([means_c.real, means_c.imag], -1)
    return means, covs + floor * ops.eye_like(mu_u)
