"""min_distance_series equals a per-pair shapely reference."""

import numpy as np
import pandas as pd

from sumo_uasmpc.metrics.geometry import footprint, min_distance_series


def test_min_distance_matches_pairwise_reference():
    rng = np.random.default_rng(0)
    ego = pd.DataFrame(dict(t=np.round(np.arange(20) * 0.1, 1), x=rng.uniform(-5, 5, 20),
                            y=rng.uniform(-5, 5, 20), heading=rng.uniform(-3, 3, 20),
                            length=4.8, width=1.8))
    rows = [(t, rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-3, 3), 4.0, 2.0)
            for t in ego["t"][:-1] for _ in range(rng.integers(1, 5))]
    agents = pd.DataFrame(rows, columns=["t", "x", "y", "heading", "length", "width"])
    got = min_distance_series(ego, agents)
    for i, e in ego.iterrows():
        here = agents[np.isclose(agents["t"], e["t"])]
        ref = min((footprint(e.x, e.y, e.heading, e.length, e.width).distance(
            footprint(a.x, a.y, a.heading, a.length, a.width)) for a in here.itertuples()),
            default=np.inf)
        assert got[i] == ref
    assert np.isinf(got[-1]) and (got[:-1] >= 0).all()


def test_footprint_contacts_equal_a_polygon_test_of_every_agent():
    """The loop's contact check (circumscribed-circle prefilter, then polygons) finds exactly
    the agents whose footprint a shapely test against every agent finds, also at touching
    distance (random poses and sizes around the ego, many of them overlapping)."""
    from sumo_uasmpc.sim.loop import footprint_contacts
    from sumo_uasmpc.types import AgentState, EgoState, Observation

    rng = np.random.default_rng(1)
    found = 0
    for _ in range(300):
        ego = EgoState(rng.uniform(-2, 2, 2), np.zeros(2), float(rng.uniform(-3, 3)), 0.0, 4.8, 1.8)
        agents = []
        for i in range(8):
            length, width = float(rng.uniform(0.5, 12.0)), float(rng.uniform(0.5, 2.6))
            agents.append(AgentState(f"a{i}", ego.position + rng.uniform(-9, 9, 2), np.zeros(2),
                                     float(rng.uniform(-3, 3)), 0.0, length, width))
        got = footprint_contacts(Observation(time=0.0, ego=ego, agents=tuple(agents)))
        e = footprint(ego.position[0], ego.position[1], ego.heading, ego.length, ego.width)
        ref = [i for i, a in enumerate(agents)
               if e.intersects(footprint(a.position[0], a.position[1], a.heading, a.length, a.width))]
        assert got == ref
        found += len(ref)
    assert found > 100  # the case is not vacuous
    # touching corners: an agent exactly one ego length ahead, end to end
    ego = EgoState(np.zeros(2), np.zeros(2), 0.0, 0.0, 4.8, 1.8)
    touch = AgentState("t", np.array([4.8, 0.0]), np.zeros(2), 0.0, 0.0, 4.8, 1.8)
    assert footprint_contacts(Observation(time=0.0, ego=ego, agents=(touch,))) == [0]
