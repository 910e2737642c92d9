"""The ego vehicle: a tracking controller drives a kinematic bicycle along the planned trajectory.

UA-SMPC plans with the paper's single integrator at its own dt (0.3 s or 0.8 s): its plan is a
polyline whose first segment is a chord 0.3 s or 0.8 s long. Steering towards that chord cuts
every curve (the first wave's actuator did, and left the drivable area on the long horizon with
no other vehicle at all). Here the ego is a car, as in nuPlan's closed loop (an LQR tracker
driving a kinematic bicycle). Each 0.1 s simulation step:

1. :func:`plan_curve` fits a smooth curve through the plan of the **most likely mode** (the
   mode with the largest weight p^j; all modes share the first control, and the plan is
   re-solved every step, so only the first 0.1 s of the curve is ever driven): a cubic spline
   in time per coordinate through the planned centre positions, clamped at t = 0 to the
   current velocity, so it leaves the ego tangentially. It is turned into a rear-axle
   reference (position, heading, speed, acceleration, curvature) sampled every 0.05 s.
2. :class:`Tracker` computes the commands. Longitudinal: the reference speed and acceleration
   a short preview ahead (the actuator lag) plus a proportional speed correction; below a
   stopping speed, nuPlan's stopping controller (a = -gain * v). Lateral: a finite-horizon
   LQR (as nuPlan's) on the rear axle's lateral error, heading error and steering angle, with
   the steering rate as input, over the curve's next 2 s with the curve's own speed and
   curvature at each step (the kinematic bicycle linearised in the heading error); the first
   of the optimal steering rates is applied.
3. :class:`KinematicBicycle` integrates the rear-axle kinematic bicycle over the step
   (midpoint rule) with first-order actuator lags (nuPlan's 0.2 s on the acceleration, 0.05 s
   on the steering angle) and hard limits on acceleration, steering angle and steering rate.
   It never reverses: the speed stops at 0.

Frames and units: world frame [m], headings [rad] (0 = east, counter-clockwise), speeds [m/s],
accelerations [m/s^2]. The rear axle lies ``rear_axle_to_center`` metres behind the footprint
centre along the heading.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = [
    "KinematicBicycle",
    "PlannedCurve",
    "Tracker",
    "TrackerParams",
    "VehicleParams",
    "VehicleState",
    "EgoVehicle",
    "plan_curve",
]


@dataclass(frozen=True)
class VehicleParams:
    """The ego car. Defaults: a mid-size passenger car (4.8 m x 1.8 m, 2.8 m wheelbase,
    35 deg maximum road-wheel angle, i.e. a 4 m turning radius at the rear axle).

    length, width [m]; wheelbase [m]; rear_axle_to_center [m] (centre of the footprint ahead of
    the rear axle); max_steering_angle [rad]; max_steering_rate [rad/s] (of the road wheels);
    max_accel, max_decel [m/s^2] (> 0; the hardest braking); accel_time_constant,
    steering_time_constant [s] (first-order lags of the actuators, nuPlan's 0.2 s and 0.05 s).
    """

    length: float = 4.8
    width: float = 1.8
    wheelbase: float = 2.8
    rear_axle_to_center: float = 1.4
    max_steering_angle: float = 0.61
    max_steering_rate: float = 0.7
    max_accel: float = 1.5
    max_decel: float = 8.0
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05

    def __post_init__(self) -> None:
        for name in ("length", "width", "wheelbase", "max_steering_angle", "max_steering_rate", "max_accel",
                     "max_decel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleParams.{name} must be a finite number > 0, got {value!r}")
        for name in ("rear_axle_to_center", "accel_time_constant", "steering_time_constant"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"VehicleParams.{name} must be a finite number >= 0, got {value!r}")
        if self.max_steering_angle >= math.pi / 2:
            raise ValueError("VehicleParams.max_steering_angle must be below pi/2")
        if self.rear_axle_to_center > self.length / 2:
            raise ValueError("VehicleParams.rear_axle_to_center must lie within the footprint (<= length / 2)")

    def max_centre_curvature(self, share: float = 1.0) -> float:
        """[1/m] the curvature of the tightest circle the footprint centre can drive, times
        ``share``: the rear axle turns on R = wheelbase / tan(max_steering_angle) and the centre,
        ``rear_axle_to_center`` ahead of it, on sqrt(R^2 + b^2) (4.25 m for the defaults)."""
        r = self.wheelbase / math.tan(self.max_steering_angle)
        return share / math.hypot(r, self.rear_axle_to_center)


@dataclass(frozen=True)
class VehicleState:
    """The kinematic bicycle's state, world frame.

    x, y: rear-axle position [m]; heading [rad]; speed [m/s] (>= 0, of the rear axle, along
    the heading); accel [m/s^2] (the realised, lagged longitudinal acceleration); steering
    [rad] (road-wheel angle); yaw_rate [rad/s] (= speed tan(steering) / wheelbase);
    yaw_accel [rad/s^2] (change of the yaw rate over the last step / step).
    """

    x: float
    y: float
    heading: float
    speed: float
    accel: float = 0.0
    steering: float = 0.0
    yaw_rate: float = 0.0
    yaw_accel: float = 0.0

    def rear_axle(self) -> np.ndarray:
        """(2,) [m]."""
        return np.array([self.x, self.y])

    def center(self, params: VehicleParams) -> np.ndarray:
        """(2,) [m] footprint centre."""
        d = params.rear_axle_to_center
        return np.array([self.x + d * math.cos(self.heading), self.y + d * math.sin(self.heading)])

    def center_velocity(self, params: VehicleParams) -> np.ndarray:
        """(2,) [m/s] velocity of the footprint centre (rigid body: v + omega x d)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        lat = self.yaw_rate * params.rear_axle_to_center
        return np.array([self.speed * c - lat * s, self.speed * s + lat * c])

    @staticmethod
    def from_center(center: np.ndarray, heading: float, speed: float, params: VehicleParams,
                    accel: float = 0.0) -> "VehicleState":
        """A state at rest on the steering (straight wheels) with the given centre pose."""
        d = params.rear_axle_to_center
        return VehicleState(float(center[0]) - d * math.cos(heading), float(center[1]) - d * math.sin(heading),
                            float(heading), max(0.0, float(speed)), float(accel))


def _clip(x: float, lo: float, hi: float) -> float:
    """``float(np.clip(x, lo, hi))`` of plain floats, without numpy's per-call overhead."""
    return min(max(x, lo), hi)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class KinematicBicycle:
    """Rear-axle kinematic bicycle with actuator lags and limits (see the module docstring)."""

    def __init__(self, params: VehicleParams) -> None:
        self.params = params

    def step(self, state: VehicleState, accel_cmd: float, steering_rate_cmd: float, dt: float) -> VehicleState:
        """Propagate ``state`` by ``dt`` [s] under the commanded acceleration [m/s^2] and
        steering rate [rad/s] (both clipped to the limits first)."""
        p = self.params
        rate = _clip(float(steering_rate_cmd), -p.max_steering_rate, p.max_steering_rate)
        ideal_steer = _clip(state.steering + rate * dt, -p.max_steering_angle, p.max_steering_angle)
        steering = state.steering + dt / (dt + p.steering_time_constant) * (ideal_steer - state.steering)
        ideal_accel = _clip(float(accel_cmd), -p.max_decel, p.max_accel)
        accel = state.accel + dt / (dt + p.accel_time_constant) * (ideal_accel - state.accel)
        speed = state.speed + accel * dt
        if speed <= 0.0:  # a car does not reverse: it stands, and its acceleration is 0 then
            t_stop = state.speed / -accel if accel < 0 else 0.0
            speed, accel = 0.0, 0.0
            travel_time = min(t_stop, dt)
        else:
            travel_time = dt
        v_mid = 0.5 * (state.speed + speed) if travel_time == dt else 0.5 * state.speed
        yaw_rate_mid = v_mid * math.tan(0.5 * (state.steering + steering)) / p.wheelbase
        heading_mid = state.heading + 0.5 * yaw_rate_mid * travel_time
        x = state.x + v_mid * math.cos(heading_mid) * travel_time
        y = state.y + v_mid * math.sin(heading_mid) * travel_time
        heading = _wrap(state.heading + yaw_rate_mid * travel_time)
        yaw_rate = speed * math.tan(steering) / p.wheelbase
        return VehicleState(x, y, heading, speed, accel, steering, yaw_rate, (yaw_rate - state.yaw_rate) / dt)


@dataclass(frozen=True)
class PlannedCurve:
    """The rear-axle reference of one plan, sampled every ``dt`` seconds from now.

    t (K,) [s]; xy (K, 2) [m]; heading (K,) [rad]; speed (K,) [m/s]; accel (K,) [m/s^2];
    curvature (K,) [1/m] (signed, positive to the left); s (K,) [m] arc length from xy[0].
    """

    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    curvature: np.ndarray
    s: np.ndarray

    def at_time(self, t: float) -> tuple[float, float, float, float]:
        """(speed, accel, curvature, heading) interpolated at time ``t`` [s] (clamped)."""
        t = min(max(t, float(self.t[0])), float(self.t[-1]))
        return (float(np.interp(t, self.t, self.speed)), float(np.interp(t, self.t, self.accel)),
                float(np.interp(t, self.t, self.curvature)), float(np.interp(t, self.t, np.unwrap(self.heading))))

    def at_distance(self, s: float) -> float:
        """Curvature [1/m] at arc length ``s`` [m] (clamped)."""
        return float(np.interp(s, self.s, self.curvature))


#: [s] sampling of a PlannedCurve.
CURVE_SAMPLE = 0.05
#: [m/s] below this the curve's direction is not defined by its velocity.
_STILL = 0.05


@functools.lru_cache(maxsize=32)
def _spline_weights(knots: int, plan_dt: float, samples: int) -> np.ndarray:
    """(samples, knots + 1) W with spline(k CURVE_SAMPLE) = W @ [y_0 .. y_{knots-1}, v_0]: the
    cubic spline through values y_i at times i plan_dt with first derivative v_0 at t = 0 and
    zero second derivative at the end, evaluated at the samples (column j: the spline of the
    j-th unit data vector; the spline is linear in the data, so W @ data is the same spline)."""
    times = plan_dt * np.arange(knots)
    t = CURVE_SAMPLE * np.arange(samples)
    unit = np.eye(knots + 1)
    out = np.empty((samples, knots + 1))
    for j in range(knots + 1):
        spline = CubicSpline(times, unit[j, :knots], bc_type=((1, unit[j, knots]), (2, 0.0)))
        out[:, j] = spline(t)
    out.flags.writeable = False
    return out


def _gradient(f: np.ndarray, h: float) -> np.ndarray:
    """``np.gradient(f, h)`` of a 1-D array (central differences inside, one-sided at the
    ends, the same operations), zeros(1) for a single sample; without its generic overhead."""
    if len(f) < 2:
        return np.zeros(1)
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * h)
    out[0] = (f[1] - f[0]) / h
    out[-1] = (f[-1] - f[-2]) / h
    return out


def plan_curve(positions: np.ndarray, plan_dt: float, state: VehicleState, params: VehicleParams,
               controls: Optional[np.ndarray] = None, duration: Optional[float] = None) -> PlannedCurve:
    """The rear-axle reference through one mode's planned centre positions.

    positions: (N + 1, 2) [m] planned footprint-centre positions at times k * plan_dt (row 0 =
    the current centre); state: the ego's current state. The centre's path P(t) is a cubic
    spline in time through the positions, clamped at t = 0 to the current centre velocity (the
    curve leaves the ego tangentially), sampled every ``CURVE_SAMPLE`` s. The rear axle of a
    car whose centre follows P trails it at distance d (``rear_axle_to_center``) without side
    slip: its path is the tractrix of P, ``R_k = P_k - d unit(P_k - R_{k-1})`` from the current
    rear axle. Unlike the offset ``P - d t_hat`` it never amplifies the curvature of a sharp
    plan, and on a circle of radius r it is the circle of radius sqrt(r^2 - d^2), exactly what
    a car's rear axle does. Headings point from R to P; curvature is dheading/ds of R.
    controls: (N, 2) [m/s] the mode's planned velocities; with them the speed profile runs
    through (k dt, |u_{k-1}|) from the current speed (see the comment below), else it is the
    rear axle's speed along the tractrix. duration [s]: sample only the first ``duration``
    seconds of the plan (None: all of it); every sample is the same as in the whole curve
    (the spline is fitted to the whole plan, and the tractrix runs forward from the rear axle)
    except the last one's curvature and tractrix speed (forward differences), so sample a
    little past what is read.
    """
    pos = np.asarray(positions, dtype=float)
    t_end = plan_dt * (len(pos) - 1)
    if duration is not None:
        t_end = min(t_end, float(duration))
    t = np.arange(0.0, t_end + 1e-9, CURVE_SAMPLE)
    velocity = state.center_velocity(params)
    # the spline is linear in its data (the positions and the clamped end velocity): one
    # cached matrix per plan size and sampling instead of a spline fit per step
    weights = _spline_weights(len(pos), float(plan_dt), len(t))
    centre = weights @ np.vstack([pos, velocity])  # (K, 2)
    d = params.rear_axle_to_center
    rx, ry = (float(v) for v in state.rear_axle())
    rear_l, heading_l = [(rx, ry)], [float(state.heading)]
    cl = centre.tolist()  # plain floats: this loop runs every step
    for k in range(1, len(cl)):  # the tractrix: the rear axle trails the centre at distance d
        cx, cy = cl[k]
        ox, oy = cx - rx, cy - ry
        norm = math.hypot(ox, oy)
        if norm < 1e-9 or d == 0.0:
            if d == 0.0:
                rx, ry = cx, cy
                heading_l.append(math.atan2(cy - cl[k - 1][1], cx - cl[k - 1][0]))
            else:
                heading_l.append(heading_l[-1])
            rear_l.append((rx, ry))
            continue
        rx, ry = cx - d * ox / norm, cy - d * oy / norm
        rear_l.append((rx, ry))
        heading_l.append(math.atan2(oy, ox))
    rear = np.array(rear_l)
    heading = np.array(heading_l)
    if not (np.abs(np.diff(heading)) < math.pi).all():  # np.unwrap changes nothing otherwise
        heading = np.unwrap(heading)
    step = np.hypot(*np.diff(rear, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(step)])
    speed = np.concatenate([step / CURVE_SAMPLE, step[-1:] / CURVE_SAMPLE]) if len(step) else np.zeros(1)
    curvature = np.zeros(len(t))
    if len(step):
        k_seg = np.diff(heading) / np.maximum(step, 1e-6)
        k_seg[step < 1e-4] = 0.0  # standing still: no curvature
        curvature[:-1] = k_seg
        curvature[-1] = k_seg[-1]
    if controls is not None:
        # speeds from the plan's velocities, each reached at the end of its step: the single
        # integrator jumps to u_0 at once, and matching its positions would ask a car for
        # twice the planned acceleration over the first step (2 (u_0 - v) / dt)
        knots = plan_dt * np.arange(len(controls) + 1)
        u = np.asarray(controls, dtype=float)
        values = np.concatenate(([state.speed], np.hypot(u[:, 0], u[:, 1])))
        speed = np.interp(t, knots, values)
    accel = _gradient(speed, CURVE_SAMPLE)
    return PlannedCurve(t, rear, heading, speed, accel, curvature, s)


@dataclass(frozen=True)
class TrackerParams:
    """Tracking-controller settings (defaults: nuPlan's LQR tracker where it has one).

    Longitudinal: speed_gain [1/s] proportional speed correction; speed_preview [s] how far
    ahead the reference speed and acceleration are read (the acceleration lag);
    stopping_speed [m/s] and stopping_gain [1/s]: nuPlan's stopping controller (a = -gain v
    when both the reference at the end of the tracking horizon, ``horizon`` steps: 2 s here,
    1 s in nuPlan, and the ego are slower than stopping_speed). The commanded
    acceleration changes by at most comfort_jerk [m/s^3] per second while it stays within
    [-comfort_decel, max accel] (a new plan does not jolt the car; nuPlan's comfort bound on
    the longitudinal jerk is 4.13 m/s^3), and by up to emergency_jerk when braking harder;
    the ramp starts from the previous command clipped to what the car can realise (anti-windup:
    a car that stands does not brake, the bicycle's acceleration limits).
    (A band reaching 3.8 m/s^2 was tried, so that planned stops stay jerk-limited: the slower
    onset of braking it gives caused two at-fault collisions at the zipper merge, so the band
    stays at the reference's own stopping deceleration.) comfort_accel [m/s^2]: while accelerating, the tracker keeps the longitudinal
    acceleration of the car's centre, a + d (omega^2 + omega_dot) (d = rear_axle_to_center, the
    quantity nuPlan's comfort metric bounds at 2.40 m/s^2), at or below this (it lowers a
    positive acceleration, never brakes for it): steering out of a turn while accelerating
    otherwise adds up to 1 m/s^2 to the rear axle's 1.5.
    Lateral (a finite-horizon LQR over ``horizon`` steps of the tracker's dt): q_lateral
    [1/m^2], q_heading [1/rad^2], q_steering [1/rad^2] on the errors, r_steering_rate
    [s^2/rad^2] on the input (nuPlan: [1, 10, 0] and 1). The horizon is 2 s where nuPlan's
    tracking_horizon is 1 s: its bicycle has no steering-rate limit, ours turns the wheels at
    0.7 rad/s, so a tight turn (an OSM junction's 2.4 m right turn, tighter than the car's 4 m
    circle) must be begun and unwound earlier; with 1 s the car ran 0.9 m wide and then
    overshot 1.2-2.0 m to the other side on three user networks, with 2 s 0.3-0.5 m.
    """

    speed_gain: float = 2.0
    speed_preview: float = 0.2
    stopping_speed: float = 0.2
    stopping_gain: float = 0.5
    comfort_jerk: float = 4.0
    comfort_decel: float = 3.0
    comfort_accel: float = 2.1
    emergency_jerk: float = 15.0
    horizon: int = 20
    q_lateral: float = 1.0
    q_heading: float = 10.0
    q_steering: float = 0.0
    r_steering_rate: float = 1.0


@functools.lru_cache(maxsize=8)
def _lqr_constants(h: int, dt: float, r: float, q_steering: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The parts of the tracker's LQR that depend on neither speeds nor errors, for H = h steps:
    (H, H) the input part of delta at steps 0..H-1 (dt for j < k), (H, H) r I + q_delta G'G and
    (H,) q_delta G' 1 of delta at steps 1..H (G = dt for j <= k). Read-only."""
    before = dt * np.tri(h, h, -1)
    g_delta = dt * np.tri(h, h)
    lhs0 = r * np.eye(h) + q_steering * (g_delta.T @ g_delta)
    rhs_delta = q_steering * g_delta.sum(axis=0)
    for arr in (before, lhs0, rhs_delta):
        arr.flags.writeable = False
    return before, lhs0, rhs_delta


class Tracker:
    """Commands (acceleration, steering rate) that make the bicycle follow a PlannedCurve.

    Lateral control is a finite-horizon LQR over the curve's next ``horizon`` tracker steps,
    as nuPlan's: the rear axle's errors e = (lateral, heading, steering angle) relative to
    the curve evolve as e_y' = v e_psi, e_psi' = v (delta / L - kappa), delta' = u (kinematic
    bicycle linearised in the heading error, tan delta ~ delta), with the curve's own speed v_k
    and curvature kappa_k at each step; the steering rates u_0..u_{H-1} minimising
    sum_k e_k' Q e_k + r u_k^2 are a linear least-squares problem, and u_0 is applied. Because
    the plan starts at the ego, the errors at t = 0 are ~0: the controller is driven by the
    curve ahead (its curvature profile) and by the steering the car already has.
    """

    def __init__(self, vehicle: VehicleParams, params: Optional[TrackerParams] = None, dt: float = 0.1) -> None:
        self.vehicle = vehicle
        self.params = params or TrackerParams()
        self.dt = float(dt)
        self._last_accel = 0.0  # [m/s^2] the previous command (jerk limit)
        if self.params.horizon < 1:
            raise ValueError("TrackerParams.horizon must be >= 1")

    @property
    def lookahead(self) -> float:
        """[s] how far ahead of now :meth:`command` reads a curve (the speed preview and the
        LQR horizon), plus two samples for the finite differences at its end."""
        tp = self.params
        return max(tp.speed_preview, self.dt * tp.horizon) + 2.0 * CURVE_SAMPLE

    def _steering_rate(self, e0: np.ndarray, speeds: np.ndarray, kappas: np.ndarray) -> float:
        """u_0 of the finite-horizon LQR: e0 (3,) initial errors; speeds, kappas (H,).

        The linearised dynamics z_{k+1} = A_k z_k + B u_k + c_k of z = (e_y, e_psi, delta) are
        three running sums, so the stacked predictions e_k = f_k + G_k U (k = 1..H) are built
        with cumulative sums instead of H 3x3 products (equal to rounding to the step-by-step
        form, ``tests/test_vehicle.py::lqr_steering_rates_reference``):
        delta_{k+1} = delta_k + dt u_k, e_psi_{k+1} = e_psi_k + b_k delta_k + c_k with
        b_k = v_k dt / L and c_k = -v_k kappa_k dt, e_y_{k+1} = e_y_k + a_k e_psi_k with a_k = v_k dt.
        """
        tp, dt, wb = self.params, self.dt, self.vehicle.wheelbase
        h = len(speeds)
        v = np.asarray(speeds, float)
        a, b = v * dt, v * (dt / wb)
        y0, psi0, delta0 = np.asarray(e0, float).tolist()
        before, lhs0, rhs_delta = _lqr_constants(h, dt, tp.r_steering_rate, tp.q_steering)
        # rows k = 0..H-1 hold the state at step k + 1, columns the inputs u_j
        g_psi = np.cumsum(b[:, None] * before, axis=0)
        f_psi = psi0 + np.cumsum(b * delta0 - v * kappas * dt)
        # e_y_{k+1} integrates e_psi at steps 0..k: e_psi_0 (no input part), then rows 0..k-1
        g_y = np.zeros((h, h))
        np.cumsum(a[1:, None] * g_psi[:-1], axis=0, out=g_y[1:])
        f_y = y0 + np.cumsum(a * np.concatenate(([psi0], f_psi[:-1])))
        lhs = lhs0 + tp.q_lateral * (g_y.T @ g_y) + tp.q_heading * (g_psi.T @ g_psi)
        rhs = -(tp.q_lateral * (g_y.T @ f_y) + tp.q_heading * (g_psi.T @ f_psi) + delta0 * rhs_delta)
        return float(np.linalg.solve(lhs, rhs)[0])

    def command(self, state: VehicleState, curve: PlannedCurve) -> tuple[float, float]:
        """(acceleration [m/s^2], steering rate [rad/s]) for the next step."""
        tp = self.params
        # np.interp holds the end values outside the curve, as ``at_time`` clamps
        v_ref = float(np.interp(tp.speed_preview, curve.t, curve.speed))
        a_ref = float(np.interp(tp.speed_preview, curve.t, curve.accel))
        v_later = float(np.interp(self.dt * tp.horizon, curve.t, curve.speed))  # nuPlan: at the tracking horizon
        if v_later < tp.stopping_speed and state.speed < tp.stopping_speed:
            accel = -tp.stopping_gain * state.speed
        else:
            accel = a_ref + tp.speed_gain * (v_ref - state.speed)
        jerk = tp.emergency_jerk if accel < -tp.comfort_decel else tp.comfort_jerk
        base = self._rate_limit_base(state)
        accel = _clip(float(accel), base - jerk * self.dt, base + jerk * self.dt)
        # errors of the rear axle against the curve at its nearest point
        here = state.rear_axle()
        k = min(int(np.argmin(np.hypot(*(curve.xy - here).T))), len(curve.t) - 2)
        seg = curve.xy[k + 1] - curve.xy[k]
        seg_len = float(np.hypot(*seg))
        if seg_len > 1e-9:
            tangent = seg / seg_len
            along = _clip(float((here - curve.xy[k]) @ tangent), 0.0, seg_len)
        else:
            tangent, along = np.array([math.cos(curve.heading[k]), math.sin(curve.heading[k])]), 0.0
        e_y = float((here - curve.xy[k]) @ np.array([-tangent[1], tangent[0]]))
        t_here = float(curve.t[k]) + (along / seg_len * CURVE_SAMPLE if seg_len > 1e-9 else 0.0)
        e_psi = _wrap(state.heading - float(np.interp(t_here, curve.t, curve.heading)))
        times = t_here + self.dt * np.arange(tp.horizon)
        speeds = np.maximum(np.interp(times, curve.t, curve.speed), 0.0)
        kappas = np.interp(times, curve.t, curve.curvature)
        rate = self._steering_rate(np.array([e_y, e_psi, state.steering]), speeds, kappas)
        accel = self._centre_accel_capped(state, accel, rate)
        self._last_accel = accel
        return float(accel), rate

    def _rate_limit_base(self, state: VehicleState) -> float:
        """[m/s^2] the acceleration the jerk limit ramps from: the previous command, clipped to
        what the car can still realise (anti-windup). A car that stands realises no negative
        acceleration, and the bicycle clips commands to [-max_decel, max_accel]; ramping a release
        from a command beyond that (say -3 m/s^2 held while the car stood) spent up to a second on
        commands that changed nothing. The actuator's lag is not windup: a command ahead of the
        lagged acceleration still takes effect, so it is kept."""
        p = self.vehicle
        low = 0.0 if state.speed <= 0.0 else -p.max_decel
        return min(max(self._last_accel, low), p.max_accel)  # plain floats: this runs every step

    def centre_accel(self, state: VehicleState, accel_cmd: float, rate_cmd: float) -> float:
        """The longitudinal acceleration of the car's centre after one step under these
        commands, a' + d (omega'^2 + (omega' - omega) / dt) [m/s^2] (``BicycleModel.step``'s
        lags and limits; nuPlan's rear-axle-to-centre shift)."""
        p, dt = self.vehicle, self.dt
        steer = _clip(state.steering + _clip(float(rate_cmd), -p.max_steering_rate, p.max_steering_rate) * dt,
                      -p.max_steering_angle, p.max_steering_angle)
        steer = state.steering + dt / (dt + p.steering_time_constant) * (steer - state.steering)
        a = state.accel + dt / (dt + p.accel_time_constant) * (_clip(float(accel_cmd), -p.max_decel, p.max_accel)
                                                              - state.accel)
        omega = max(state.speed + a * dt, 0.0) * math.tan(steer) / p.wheelbase
        return a + p.rear_axle_to_center * (omega * omega + (omega - state.yaw_rate) / dt)

    def _centre_accel_capped(self, state: VehicleState, accel: float, rate: float) -> float:
        """``accel`` lowered (not below 0) until the centre's acceleration is <= comfort_accel."""
        cap = self.params.comfort_accel
        if accel <= 0.0 or self.centre_accel(state, accel, rate) <= cap:
            return accel
        if self.centre_accel(state, 0.0, rate) > cap:
            return 0.0
        lo, hi = 0.0, accel  # centre_accel increases with the command: bisect for the bound
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.centre_accel(state, mid, rate) <= cap else (lo, mid)
        return lo


class EgoVehicle:
    """The ego as the loop drives it: a tracker and a bicycle with one state.

    ``drive(positions, plan_dt, controls)`` advances the state by one simulation step ``dt``
    along the given planned centre positions (the most likely mode's, (N + 1, 2) [m]) at its
    planned velocities, and returns it.
    """

    def __init__(self, params: VehicleParams, state: VehicleState, dt: float = 0.1,
                 tracker: Optional[TrackerParams] = None) -> None:
        self.params = params
        self.state = state
        self.dt = float(dt)
        self.bicycle = KinematicBicycle(params)
        self.tracker = Tracker(params, tracker, dt)
        self.tracker._last_accel = state.accel

    def drive(self, positions: np.ndarray, plan_dt: float, controls: Optional[np.ndarray] = None) -> VehicleState:
        """One step along a mode's planned centre positions (N + 1, 2) [m] and, if given, its
        planned velocities (N, 2) [m/s] (the speed profile to follow)."""
        # only the part the tracker reads: a long-horizon plan is 8 s, 160 samples of tractrix
        curve = plan_curve(positions, plan_dt, self.state, self.params, controls, self.tracker.lookahead)
        accel, rate = self.tracker.command(self.state, curve)
        self.state = self.bicycle.step(self.state, accel, rate, self.dt)
        return self.state

    def reset_to(self, state: VehicleState) -> None:
        self.state = replace(state)
