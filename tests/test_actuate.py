"""The ego actuator: exact single integrator inside the limits, bounded outside them."""

import math

import numpy as np

from sumo_uasmpc.sim.loop import MAX_YAW_ACCEL, MAX_YAW_RATE, MIN_TURN_RADIUS, actuate
from sumo_uasmpc.types import EgoState


def _ego(speed=10.0, heading=0.0):
    v = speed * np.array([math.cos(heading), math.sin(heading)])
    return EgoState(position=np.array([1.0, 2.0]), velocity=v, heading=heading, speed=speed)


def test_within_limits_is_the_single_integrator():
    ego = _ego(10.0, 0.3)
    u = 10.2 * np.array([math.cos(0.35), math.sin(0.35)])
    # already turning at 0.5 rad/s: the new heading is reachable within every limit
    pos, heading, speed, rate = actuate(ego, u, 0.1, max_accel=3.0, max_decel=8.0, yaw_rate=0.5)
    np.testing.assert_allclose(pos, ego.position + 0.1 * u, atol=1e-12)
    assert math.isclose(rate, 0.5)
    assert math.isclose(speed, 10.2) and math.isclose(heading, 0.35)


def test_speed_change_is_bounded():
    ego = _ego(10.0)
    _, _, faster, _ = actuate(ego, np.array([20.0, 0.0]), 0.1, 3.0, 8.0)
    _, _, slower, _ = actuate(ego, np.array([0.0, 0.0]), 0.1, 3.0, 8.0)
    assert math.isclose(faster, 10.3) and math.isclose(slower, 9.2)


def test_never_reverses_and_keeps_heading_when_stopping():
    ego = _ego(0.5, 1.0)
    pos, heading, speed, _ = actuate(ego, np.array([-5.0, 0.0]), 0.1, 3.0, 8.0)
    assert speed == 0.0 and heading == 1.0  # backwards command = brake, never reverse
    np.testing.assert_allclose(pos, ego.position)
    _, heading, speed, _ = actuate(_ego(5.0, 1.0), np.array([0.01, 0.0]), 0.1, 3.0, 8.0)
    assert heading == 1.0 and math.isclose(speed, 4.2)


def test_heading_rate_is_bounded():
    ego = _ego(10.0, 0.0)
    _, heading, _, _ = actuate(ego, np.array([1.0, 10.0]), 0.1, 3.0, 8.0, yaw_rate=MAX_YAW_RATE)
    assert math.isclose(heading, MAX_YAW_RATE * 0.1)
    _, heading, _, _ = actuate(_ego(10.0, 3.1), np.array([-10.0, -4.0]), 0.1, 3.0, 8.0,
                               yaw_rate=MAX_YAW_RATE)
    # turns the short way through +-pi, and the result is wrapped into (-pi, pi]
    turned = (heading - 3.1 + math.pi) % (2 * math.pi) - math.pi
    assert math.isclose(turned, MAX_YAW_RATE * 0.1) and -math.pi < heading <= math.pi


def test_a_creeping_car_cannot_turn_on_the_spot():
    """At 0.4 m/s a sideways command turns the heading by at most distance / MIN_TURN_RADIUS."""
    _, heading, speed, _ = actuate(_ego(0.4, 0.0), np.array([0.3, 0.4]), 0.1, 3.0, 8.0, yaw_rate=1.0)
    assert math.isclose(heading, speed * 0.1 / MIN_TURN_RADIUS)


def test_yaw_rate_changes_gradually():
    """From driving straight, a sharp turn command raises the yaw rate by MAX_YAW_ACCEL * step
    per step, so the yaw acceleration stays within nuPlan's comfort bound."""
    ego, rate = _ego(10.0, 0.0), 0.0
    rates = []
    for _ in range(5):
        pos, heading, speed, rate = actuate(ego, np.array([0.0, 10.0]) + 1.0, 0.1, 3.0, 8.0, rate)
        rates.append(rate)
        ego = EgoState(position=pos, velocity=speed * np.array([math.cos(heading), math.sin(heading)]),
                       heading=heading, speed=speed)
    np.testing.assert_allclose(rates, MAX_YAW_ACCEL * 0.1 * np.arange(1, 6))
