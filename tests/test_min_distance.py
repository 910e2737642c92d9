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
