"""Overlap rectangles that follow the headings (``planning.keepout``) and the lateral weight:
headings from the reference and the predicted motion, the rectangles' sufficiency for the real
footprints, the paper's rectangles with ``keepout_frame='current'``, and plans that follow
turns and brake for a crossing pedestrian instead of swerving when the lateral weight is on."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sumo_uasmpc.metrics.geometry import footprint
from sumo_uasmpc.planning.collision import chi2_radius, overlap_half_extents
from sumo_uasmpc.planning.keepout import ego_headings, motion_headings, overlap_geometry, reference_headings
from sumo_uasmpc.planning.uasmpc import UASMPC, UASMPCConfig
from sumo_uasmpc.types import Horizon, PlannerInput, ReferenceTrajectory
from test_uasmpc import agent, cv_prediction, ego_at, margins_of, straight_ref

DT, N = 0.3, 10


def turn(radius: float = 12.0, speed: float = 6.0) -> np.ndarray:
    """(N + 1, 2) positions of a left turn of ``radius`` [m] starting at the origin heading +x."""
    s = speed * DT * np.arange(N + 1)
    return np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], axis=1)


def test_reference_headings_follow_the_turn_and_carry_through_a_stop():
    pos = turn()
    h = reference_headings(pos, None, 0.0)
    s_mid = 6.0 * DT * (np.arange(1, N + 1) - 0.5)  # a chord's direction is the arc's at its middle
    assert np.allclose(h, s_mid / 12.0, atol=1e-9)
    # a reference standing at a stop line: the route's direction, else the fallback
    still = np.repeat(pos[:1], N + 1, axis=0)
    path = np.stack([np.zeros(30), 0.1 * np.arange(30)], axis=1)  # the route heads +y
    assert np.allclose(reference_headings(still, path, 0.3), np.pi / 2)
    assert np.allclose(reference_headings(still, None, 0.3), 0.3)
    # stopping halfway: the last moving direction is kept
    half = pos.copy()
    half[6:] = pos[5]
    assert np.allclose(reference_headings(half, None, 0.0)[5:], reference_headings(pos, None, 0.0)[4])


def test_motion_headings_of_moving_and_standing_agents():
    start = np.array([[0.0, 0.0], [5.0, 5.0]])
    k = np.arange(1, N + 1)[:, None]
    means = np.stack([start[0] + DT * k * np.array([0.0, 4.0]),  # north at 4 m/s
                      start[1] + DT * k * np.array([0.1, 0.0])])  # creeping at 0.1 m/s: standing
    h = motion_headings(start, means, np.array([0.0, 2.0]), DT)
    assert np.allclose(h[0], np.pi / 2) and np.allclose(h[1], 2.0)


def test_current_frame_is_the_papers_rectangle():
    means = np.zeros((2, 3, N, 2)) + np.arange(N)[:, None]  # two modes, three agents
    lengths, widths, heads = np.array([4.5, 0.5, 2.0]), np.array([1.8, 0.5, 0.7]), np.array([0.3, -1.0, 2.0])
    half, angle = overlap_geometry("current", 5.0, 2.0, 0.7, np.zeros(N), lengths, widths, heads,
                                   np.zeros((3, 2)), means, DT)
    assert half.shape == (2, 3, N, 2) and np.allclose(angle, 0.7)
    for i in range(3):
        assert np.allclose(half[:, i], overlap_half_extents(5.0, 2.0, lengths[i], widths[i], heads[i] - 0.7))


def test_ego_headings_settle_onto_the_reference_as_the_ego_moves():
    pos = turn()
    ref_h = reference_headings(pos, None, 0.0)
    assert np.allclose(ego_headings(ref_h, pos, ref_h[0]), ref_h)  # no error: the reference's
    h = ego_headings(ref_h, pos, ref_h[0] + 0.4)
    err = h - ref_h
    s = np.cumsum(np.hypot(*np.diff(pos, axis=0).T))  # distance along the reference (chords) to step k
    assert np.allclose(err, 0.4 * np.exp(-s / 5.0)) and np.all(np.diff(err) < 0)
    # standing still (a reference at a stop line) the ego keeps its heading error
    still = np.repeat(pos[:1], N + 1, axis=0)
    assert np.allclose(ego_headings(np.zeros(N), still, -0.5), -0.5)
    # the error is wrapped: a heading of 3.1 against a reference of -3.1 is 0.08 off (clockwise), not 6.2
    assert np.allclose(ego_headings(np.full(N, -3.1), still, 3.1) + 3.1, 6.2 - 2 * np.pi)


@pytest.mark.parametrize("frame", ["path", "current"])
def test_points_outside_the_keepout_never_overlap_the_agent(frame):
    """Tiny covariances: the keep-out region is the overlap rectangle. An ego centre outside it
    at step k, the ego at its expected heading there (the reference's plus its current heading
    error, settling: ``ego_headings``) and the agent at its predicted motion's, must not
    overlap the agent's footprint. The path frame guarantees this at every step of a turn, for
    cars, buses and pedestrians (its box is the smaller of the ego-frame and agent-frame
    bounds); the paper's rectangle, frozen at the current headings, misses overlaps once the two
    have turned (counted, and expected)."""
    rng = np.random.default_rng(3)
    misses = checked = agent_frame = 0
    sizes = ((4.5, 1.8), (12.0, 2.5), (0.3, 0.5))  # car, bus, pedestrian (length, width) [m]
    pos = turn(radius=10.0, speed=8.0)  # ~1.4 rad over the horizon
    ref_h = reference_headings(pos, None, 0.0)
    for _ in range(300):
        # an agent driving the same turn nearby, or crossing it at a random heading
        k = int(rng.integers(0, N))
        a_heading = float(rng.uniform(-np.pi, np.pi))
        speed = rng.uniform(2.0, 8.0)
        a_start = pos[k] + rng.normal(0, 4, 2)
        means = a_start + DT * (np.arange(1, N + 1)[:, None] - k) * speed * np.array([np.cos(a_heading), np.sin(a_heading)])
        means = means[None, None]  # (M, A, N, 2) with M = A = 1
        a_start_prev = means[0, 0, 0] - DT * speed * np.array([np.cos(a_heading), np.sin(a_heading)])
        err = float(rng.uniform(-0.3, 0.3))  # the ego's heading now, off the reference's
        expected = ego_headings(ref_h, pos, ref_h[0] + err)  # its heading at each step
        a_len, a_wid = sizes[int(rng.integers(0, len(sizes)))]
        half, angle = overlap_geometry(frame, 4.5, 1.8, ref_h[0] + err, expected, a_len, a_wid, a_heading,
                                       a_start_prev, means, DT)
        ego_c = pos[k + 1] + rng.normal(0, 2.5, 2)
        prob = SimpleNamespace(mu=means, cov=np.broadcast_to(1e-8 * np.eye(2), (1, 1, N, 2, 2)), half=half,
                               angle=angle)  # the part of the planner's problem margins_of reads
        m = margins_of(prob, np.broadcast_to(ego_c, (1, N, 2)), 0, 0.95)[0, k] + chi2_radius(0.95)
        if m <= 1e-6:
            continue  # inside the keep-out: nothing is claimed
        checked += 1
        ego_fp = footprint(ego_c[0], ego_c[1], expected[k], 4.5, 1.8)
        agent_fp = footprint(means[0, 0, k, 0], means[0, 0, k, 1], a_heading, a_len, a_wid)
        misses += ego_fp.intersects(agent_fp)
        agent_frame += not np.isclose(angle[0, 0, k], expected[k])
    assert checked > 150
    if frame == "path":
        assert misses == 0 and agent_frame > 10  # the buses' boxes mostly in their own frame
    else:
        assert misses > 0


def planner(lateral_weight: float) -> UASMPC:
    return UASMPC(UASMPCConfig(horizon=Horizon(DT, N), a_max=2, modes=1, lateral_weight=lateral_weight, max_iter=300))


def cross_track(plan, ref: ReferenceTrajectory) -> float:
    """Largest distance [m] of the planned positions from the reference across it."""
    h = reference_headings(ref.positions, None, 0.0)
    normals = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return float(np.abs(np.einsum("mkc,kc->mk", plan.positions[:, 1:] - ref.positions[1:], normals)).max())


def pedestrian_crossing(lateral_weight: float) -> tuple[float, float]:
    """A pedestrian crosses 15 m ahead from the right at 1.4 m/s, the ego comes at 8 m/s; 15
    closed-loop steps. Returns (largest planned lateral offset [m], lowest speed [m/s])."""
    pl, ego, offset, slowest = planner(lateral_weight), ego_at((0.0, 0.0), 0.0, 8.0), 0.0, np.inf
    for step in range(15):
        ped = agent("p", (15.0, -3.0 + 1.4 * DT * step), (0.0, 1.4), 0.5, 0.5)
        ref = straight_ref((ego.position[0], 0.0), 0.0, 8.0)
        plan = pl.plan(PlannerInput(ego, (ped,), (cv_prediction(ped, 0.05, 0.02),), ref))
        assert plan.success, plan.solver_message  # a solved or least-violation plan, no fallback
        offset = max(offset, float(np.abs(plan.positions[0, :, 1]).max()))
        ego = ego_at(ego.position + DT * plan.control, 0.0, float(np.hypot(*plan.control)))
        slowest = min(slowest, float(np.hypot(*plan.control)))
    return offset, slowest


def test_lateral_weight_follows_turns_and_brakes_rather_than_swerves():
    """The paper's isotropic cost (lateral_weight 1) trades a metre across the lane for a metre
    of progress: it cuts a 12 m turn by 0.8 m and swerves 2.7 m around a crossing pedestrian
    at almost full speed. Lateral weight 10 cuts the turn by less and slows down instead
    (measured 0.51 m; 1.9 m and 4.3 m/s)."""
    pos = turn(radius=12.0, speed=8.0)
    ref = ReferenceTrajectory(pos, np.diff(pos, axis=0) / DT, DT, 10.0, 8.0)
    ego = ego_at((0.0, 0.0), 0.0, 8.0)
    iso, weighted = (cross_track(planner(w).plan(PlannerInput(ego, (), (), ref)), ref) for w in (1.0, 10.0))
    assert weighted < 0.7 * iso
    (swerve, fast), (offset, slow) = pedestrian_crossing(1.0), pedestrian_crossing(10.0)
    assert offset < swerve - 0.5
    assert slow < fast - 2.0


@pytest.mark.parametrize("heading_error", [0.1, 0.3])
def test_a_bus_in_the_opposite_lane_does_not_stall_an_ego_still_in_its_turn(heading_error):
    """A 12 m bus stands in the opposite lane (3.5 m to the left, facing the ego); the ego,
    slow and still ``heading_error`` rad into its turn, follows a straight reference at 4 m/s.
    In the ego's frame the bus's bounding box is 1.1 m wider (half-width) at 0.3 rad and the ego stalled
    (first control 0.01 m/s, measured before the agent-frame box); bounded in the bus's own
    frame, the same Minkowski sum leaves the lane free."""
    pl = UASMPC(UASMPCConfig(horizon=Horizon(DT, N), a_max=2, modes=1, lateral_weight=10.0, max_iter=300))
    ego = ego_at((0.0, 0.0), heading_error, 0.5, 4.5, 1.8)
    still = agent("bus", (9.0, 3.5), (0.0, 0.0), 12.0, 2.5)
    bus = type(still)("bus", still.position, still.velocity, np.pi, 0.0, 12.0, 2.5)
    ref = straight_ref((0.0, 0.0), 0.0, 4.0)
    inp = PlannerInput(ego, (bus,), (cv_prediction(bus, 0.02),), ref)
    plan = pl.plan(inp)
    assert plan.status == "solved" and plan.violation == 0.0
    assert np.hypot(*plan.control) > 1.0  # accelerating from 0.5 m/s, not stalled
    assert np.linalg.norm(plan.positions[0, -1] - ref.positions[-1]) < 0.5
    half, _ = overlap_geometry("path", 4.5, 1.8, heading_error, np.full(N, heading_error), 12.0, 2.5, np.pi,
                               bus.position, np.broadcast_to(bus.position, (1, 1, N, 2)), DT)
    assert np.allclose(half[0, 0, 0], overlap_half_extents(12.0, 2.5, 4.5, 1.8, heading_error))  # the bus's frame
