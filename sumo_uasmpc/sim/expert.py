"""The expert: the same scenario and seed with the ego driven by SUMO's own driver model.

Its trajectory is the reference of the ego-progress metric. It depends only on the scenario
files, the ego's route and vType, the seed and the step length, so it is cached on disk under
``$SUMO_UASMPC_CACHE`` (default ``~/.cache/sumo-uasmpc``) keyed by a hash of all of those
(file *contents*, not names, so an edited network invalidates the cache).

The cache is an optimisation, never a source of errors: an entry is checked when it is read
(a Parquet table with exactly ``EXPERT_COLUMNS``, finite numbers, times increasing, and the
SHA-256 of its values that was stored in its metadata when it was written, which a bit flip
that still decodes does not match); a corrupt,
wrong-schema or unreadable entry is recomputed and replaced with one warning naming the file,
and a cache that cannot be written (read-only, a file where its folder should be) is skipped
with one warning: the trajectory is then computed in memory.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd

from sumo_uasmpc.files import atomic_write

log = logging.getLogger(__name__)

EXPERT_COLUMNS = ["t", "x", "y", "heading", "speed"]
#: Parquet metadata key of an entry's checksum.
DIGEST_KEY = b"sumo_uasmpc.expert.sha256"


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

    Returns one row per step: t [s], x, y [m] (centre), heading [rad], speed [m/s]. The expert
    is the first simulation of an episode: SUMO refusing to load the scenario (a route with an
    unknown edge, a truncated route file) raises ``ScenarioError`` naming the files.
    """
    from sumo_uasmpc.scenarios import ScenarioError
    from sumo_uasmpc.sumo.bridge import SumoBridge, SumoError

    rows = []
    with SumoBridge(run, ego, controlled=False, radius=radius, a_max=1) as bridge:
        try:
            bridge.start()
        except SumoError as exc:
            files = ", ".join(str(p) for p in (*run.route_files, *run.additional_files)) or str(run.net_file)
            raise ScenarioError(files, "scenario", f"SUMO cannot run this scenario: {_one_line(exc)}") from None
        t0 = bridge.time
        while bridge.ego_present() and bridge.time - t0 < time_limit:
            e = bridge.observe().ego
            rows.append((bridge.time, float(e.position[0]), float(e.position[1]), e.heading, e.speed))
            bridge.step()
    return pd.DataFrame(rows, columns=EXPERT_COLUMNS)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def check_expert_frame(frame: pd.DataFrame) -> Optional[str]:
    """Why ``frame`` is not an expert trajectory (None if it is one)."""
    if list(frame.columns) != EXPERT_COLUMNS:
        return f"columns {list(frame.columns)}, expected {EXPERT_COLUMNS}"
    values = frame.to_numpy()
    if len(frame) and (values.dtype.kind != "f" or not np.isfinite(values).all()):
        return "non-finite or non-numeric values"
    if len(frame) > 1 and not (np.diff(frame["t"].to_numpy()) > 0).all():
        return "times not increasing"
    return None


def _digest(frame: pd.DataFrame) -> bytes:
    values = np.ascontiguousarray(frame[EXPERT_COLUMNS].to_numpy(dtype=np.float64))
    return hashlib.sha256(values.tobytes()).hexdigest().encode()


def _write_entry(path: Path, frame: pd.DataFrame) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), DIGEST_KEY: _digest(frame)})
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def _read_entry(path: Path) -> Optional[pd.DataFrame]:
    """The cached trajectory at ``path``; None (with one warning) if it is absent or unusable."""
    import pyarrow.parquet as pq

    if not path.is_file():  # also a file where a cache folder should be: the write says so
        return None
    try:
        table = pq.read_table(path)
        frame = table.to_pandas()
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many types for a damaged file
        log.warning("expert cache entry %s is unreadable (%s): recomputing it", path, _one_line(exc)[:200])
        return None
    problem = check_expert_frame(frame)
    stored = (table.schema.metadata or {}).get(DIGEST_KEY)
    if problem is None and stored is None:
        problem = "no checksum: written by an older version"
    elif problem is None and stored != _digest(frame):
        problem = "checksum mismatch"
    if problem is not None:
        log.warning("expert cache entry %s is not an expert trajectory (%s): recomputing it", path, problem)
        return None
    return frame


def expert_trajectory(run, ego, time_limit: float, radius: float = 50.0) -> pd.DataFrame:
    """The cached expert trajectory for this scenario, ego and seed (computed on a miss, and
    when the entry is unusable; see the module docstring)."""
    path = cache_dir() / f"{expert_key(run, ego, time_limit)}.parquet"
    frame = _read_entry(path)
    if frame is not None:
        return frame
    frame = run_expert(run, ego, time_limit, radius)
    try:
        _write_entry(path, frame)
    except OSError as exc:
        log.warning("expert cache %s is not writable (%s): the expert trajectory is kept in memory only",
                    path.parent, exc.strerror or exc)
    return frame
