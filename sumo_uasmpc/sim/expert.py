"""The expert: the same scenario and seed with the ego driven by SUMO's own driver model.

Its trajectory is the reference of the ego-progress metric. It depends only on the scenario
files, the ego's route and vType, the seed and the step length, so it is cached on disk under
``$SUMO_UASMPC_CACHE`` (default ``~/.cache/sumo-uasmpc``) keyed by a hash of all of those
(file *contents*, not names, so an edited network invalidates the cache).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import pandas as pd

from sumo_uasmpc.files import write_table

EXPERT_COLUMNS = ["t", "x", "y", "heading", "speed"]


def cache_dir() -> Path:
    """Folder of cached expert trajectories (created on demand)."""
    root = Path(os.environ.get("SUMO_UASMPC_CACHE", Path.home() / ".cache" / "sumo-uasmpc"))
    return root / "expert"


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def expert_key(run, ego, time_limit: float) -> str:
    """Hash of everything the expert trajectory depends on."""
    blob = {
        "net": _file_digest(run.net_file),
        "routes": [_file_digest(p) for p in run.route_files],
        "additional": [_file_digest(p) for p in run.additional_files],
        "seed": run.seed,
        "step": run.step_length,
        "extra": list(run.extra_args),
        "ego": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(ego).items()},
        "time_limit": time_limit,
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:20]


def run_expert(run, ego, time_limit: float, radius: float = 50.0) -> pd.DataFrame:
    """Drive the ego with SUMO's model until it arrives or ``time_limit`` [s] after departure.

    Returns one row per step: t [s], x, y [m] (centre), heading [rad], speed [m/s].
    """
    from sumo_uasmpc.sumo.bridge import SumoBridge

    rows = []
    with SumoBridge(run, ego, controlled=False, radius=radius, a_max=1) as bridge:
        bridge.start()
        t0 = bridge.time
        while bridge.ego_present() and bridge.time - t0 < time_limit:
            e = bridge.observe().ego
            rows.append((bridge.time, float(e.position[0]), float(e.position[1]), e.heading, e.speed))
            bridge.step()
    return pd.DataFrame(rows, columns=EXPERT_COLUMNS)


def expert_trajectory(run, ego, time_limit: float, radius: float = 50.0) -> pd.DataFrame:
    """The cached expert trajectory for this scenario, ego and seed (computed on a miss)."""
    path = cache_dir() / f"{expert_key(run, ego, time_limit)}.parquet"
    if path.is_file():
        return pd.read_parquet(path)
    frame = run_expert(run, ego, time_limit, radius)
    write_table(path, frame)
    return frame
