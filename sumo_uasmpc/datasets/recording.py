"""Offline training data for the learned predictors: SUMO runs -> ``TrajectoryBatch`` shards.

For each :class:`~sumo_uasmpc.datasets.sources.Source` :func:`build_source`

1. generates the suite scenario (``sumo_uasmpc.scenarios.generate_scenario``) with the source's
   layout, manoeuvre, density and seed: the suite's own traffic, vTypes and class mix, so the
   predictors learn the traffic the closed loop is scored on;
2. runs SUMO with the bridge (SUMO drives every vehicle, the ego included, departing at 0 s)
   and records *every* agent of the network at every 0.1 s step (``SumoBridge.all_agents`` and
   the ego's state) for the scenario's traffic window (ego depart + time limit), with perceived
   class probabilities from a seeded :class:`~sumo_uasmpc.sim.perception.PerceptionModel`;
3. turns the tracks into samples (``features.samples_from_tracks``: 2 s history, up to 8
   neighbours, future 10 x 0.3 s "short" and 10 x 0.8 s "long"), one sample per agent every
   ``sample_every`` seconds after ``warmup``, written atomically to
   ``<out>/shards/<source>.<short|long>.npz``.

:func:`build_dataset` skips a source whose two shards exist, so an interrupted build resumes
where it stopped (a shard that cannot be read, or that does not match its manifest entry, is
built again), and rewrites ``manifest.json`` after every source (sources, split, seeds,
densities, sample counts per horizon and class, settings, build seconds).

One writer at a time: a build holds the lock file ``<out>/.lock`` (a second build into the same
folder is refused with :class:`DatasetLocked`). A source's temporary files (its generated
scenario) live in ``<out>/.work-*``, never in the system's temporary folder, and what a killed
build left there (and half-written shards) is removed on the next start. A damaged manifest or
shard read by ``store.load_manifest`` / ``store.load_split`` is one ``ValueError`` naming the
file; a damaged manifest found when resuming is recounted from the shards, and a folder built
with other settings is refused (:class:`DatasetMismatch`) rather than mixed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from sumo_uasmpc.config.run import DURATION_MAX
from sumo_uasmpc.datasets.sources import SPLITS, Source, assign_splits
from sumo_uasmpc.datasets.store import (
    DATASET_FORMAT,
    HORIZONS,
    MANIFEST_NAME,
    load_manifest,
    save_batch,
    shard_path,
    write_manifest,
)
from sumo_uasmpc.files import FileLocked, release_lock, take_lock
from sumo_uasmpc.prediction.features import FeatureConfig, SceneTracks, TrajectoryBatch, samples_from_tracks
from sumo_uasmpc.types import CLASSES, AgentState, EgoState

__all__ = ["DatasetConfig", "DatasetLocked", "DatasetMismatch", "build_dataset", "build_source", "record_tracks",
           "scenario_for"]

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
#: Prefix of a source's temporary folder inside the dataset folder.
WORK_PREFIX = ".work-"


@dataclass(frozen=True)
class DatasetConfig:
    """How the dataset is built.

    duration [s]: simulated time per source (None: the scenario's ego depart + time limit, the
    traffic window); warmup [s]: no samples before this time (the network fills up);
    sample_every [s]: one sample per agent this often; min_future: samples need at least this
    many valid future positions; perception noise/correlation/bias_scale: as the closed loop's
    ``PerceptionModel``; feature: the feature config; val_fraction / test_fraction: share of
    (scenario, seed) groups per split (at least one group each when there are >= 3 groups).
    """

    duration: Optional[float] = None
    warmup: float = 10.0
    sample_every: float = 1.0
    min_future: int = 1
    perception_noise: float = 0.5
    perception_correlation: float = 0.9
    perception_bias_scale: float = 0.5
    val_fraction: float = 0.2
    test_fraction: float = 0.2
    feature: FeatureConfig = field(default_factory=FeatureConfig)

    def __post_init__(self) -> None:
        numbers = (self.warmup, self.sample_every, self.val_fraction, self.test_fraction, self.perception_noise,
                   self.perception_correlation, self.perception_bias_scale)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers):
            raise ValueError("DatasetConfig: warmup, sample_every, the fractions and the perception settings "
                             "must be finite numbers")
        if self.duration is not None and not (math.isfinite(self.duration) and 0 < self.duration <= DURATION_MAX):
            raise ValueError(f"DatasetConfig.duration must be in (0, {DURATION_MAX:g}] s, got {self.duration}")
        if not (0 < self.sample_every <= DURATION_MAX and 0 <= self.warmup <= DURATION_MAX) or self.min_future < 1:
            raise ValueError(f"DatasetConfig: sample_every must be in (0, {DURATION_MAX:g}] s, warmup in "
                             f"[0, {DURATION_MAX:g}] s, min_future >= 1")
        if not 0 <= self.perception_noise <= 1:
            raise ValueError(f"DatasetConfig.perception_noise must be in [0, 1], got {self.perception_noise}")
        if not (0 <= self.val_fraction < 1 and 0 <= self.test_fraction < 1
                and self.val_fraction + self.test_fraction < 1):
            raise ValueError("DatasetConfig: val_fraction and test_fraction must be in [0, 1) with sum < 1")

    @staticmethod
    def from_dict(data: Mapping) -> "DatasetConfig":
        """The config stored in a manifest (``dataclasses.asdict`` form)."""
        d = dict(data)
        d["feature"] = FeatureConfig(**d.get("feature", {}))
        return DatasetConfig(**d)


def scenario_for(source: Source, work: Path):
    """The runnable suite scenario of ``source`` (its folder written under ``work``).
    ScenarioError naming the field for an unknown layout, manoeuvre or density."""
    from sumo_uasmpc.scenarios import ScenarioSpec, generate_scenario

    spec = ScenarioSpec(source.layout, source.maneuver, source.density, source.seed)
    return generate_scenario(spec, Path(work) / "scenario", overwrite=True)


# ----------------------------------------------------------------------------- recording


def record_tracks(scenario, seed: int, duration: float, cfg: DatasetConfig) -> SceneTracks:
    """Run ``scenario`` in SUMO for ``duration`` [s] (SUMO drives every vehicle, the ego
    included, departing at 0 s) and return the 0.1 s tracks of every agent with perceived
    class probabilities (``PerceptionModel`` seeded with ``seed``, step = simulation step)."""
    from sumo_uasmpc.sim.perception import PerceptionModel
    from sumo_uasmpc.sumo.bridge import EgoSpec, SumoBridge, SumoRun

    dt = cfg.feature.obs_dt
    perception = PerceptionModel(cfg.perception_noise, cfg.perception_correlation, cfg.perception_bias_scale, seed)
    run = SumoRun(scenario.net_file, scenario.route_files, seed=seed, step_length=dt,
                  extra_args=("--no-warnings", "true"))
    ego = EgoSpec(scenario.ego_route, depart=0.0, depart_speed="max", vehicle_id="ego")
    n_steps = int(round(duration / dt))
    rows: dict[str, list[tuple[int, float, float, float, np.ndarray]]] = {}
    classes: dict[str, str] = {}
    with SumoBridge(run, ego, controlled=False, radius=1.0, a_max=0, history_steps=0) as bridge:
        bridge.start()
        start = int(round(bridge.time / dt))
        for k in range(start, n_steps):
            agents = list(bridge.all_agents())
            if bridge.ego_present():  # a SUMO-driven car like any other
                agents.append(_ego_agent(bridge.ego_state()))
            for ag in agents:
                probs = perception.probs(ag.agent_id, ag.vclass, k)
                rows.setdefault(ag.agent_id, []).append((k, ag.position[0], ag.position[1], ag.heading, probs))
                classes[ag.agent_id] = ag.vclass
            bridge.step()
    ids = tuple(rows)
    a = len(ids)
    pos, head = np.zeros((a, n_steps, 2)), np.zeros((a, n_steps))
    present, probs = np.zeros((a, n_steps), bool), np.zeros((a, n_steps, len(CLASSES)))
    for i, aid in enumerate(ids):
        r = rows[aid]
        ks = np.array([x[0] for x in r])
        pos[i, ks, 0] = [x[1] for x in r]
        pos[i, ks, 1] = [x[2] for x in r]
        head[i, ks] = [x[3] for x in r]
        probs[i, ks] = np.stack([x[4] for x in r])
        present[i, ks] = True
    cls = np.array([CLASSES.index(classes[aid]) for aid in ids], np.int64)
    return SceneTracks(ids, pos, head, present, probs, cls, dt)


def _ego_agent(e: EgoState) -> AgentState:
    """The SUMO-driven ego as an ordinary car agent called 'ego'."""
    return AgentState("ego", e.position, e.velocity, e.heading, e.speed, e.length, e.width, "car")


def build_source(source: Source, out: Path, cfg: DatasetConfig) -> dict:
    """Simulate ``source`` and write its shards ``out/shards/<name>.<horizon>.npz`` (atomic).
    Returns the manifest entry (counts per horizon and class, agents, seconds)."""
    t0 = time.perf_counter()
    Path(out).mkdir(parents=True, exist_ok=True)
    # temporary files inside the dataset folder, never in the system's (see the module docstring)
    with tempfile.TemporaryDirectory(prefix=f"{WORK_PREFIX}{source.name}-", dir=out) as tmp:
        scenario = scenario_for(source, Path(tmp))
        duration = cfg.duration if cfg.duration is not None else scenario.ego_depart + scenario.time_limit
        tracks = record_tracks(scenario, source.seed, duration, cfg)
    stride = max(1, int(round(cfg.sample_every / cfg.feature.obs_dt)))
    first = int(math.ceil(cfg.warmup / cfg.feature.obs_dt))
    steps = range(first, tracks.steps, stride)
    entry = {"source": source.name, "scenario": source.scenario, "seed": source.seed, "density": source.density,
             "agents": len(tracks.agent_ids), "duration_s": duration,
             "agents_by_class": {c: int((tracks.classes == i).sum()) for i, c in enumerate(CLASSES)},
             "samples": {}, "classes": {}}
    for hname, (fdt, fsteps) in HORIZONS.items():
        batch = samples_from_tracks(tracks, fdt, fsteps, cfg.feature, steps=steps, min_future=cfg.min_future)
        save_batch(batch, shard_path(out, source.name, hname))
        entry["samples"][hname] = len(batch)
        entry["classes"][hname] = {c: int((batch.node_class == i).sum()) for i, c in enumerate(CLASSES)}
    entry["seconds"] = round(time.perf_counter() - t0, 2)
    return entry


# ----------------------------------------------------------------------------- build


class DatasetLocked(RuntimeError):
    """Another ``dataset`` build writes into the same folder."""


class DatasetMismatch(ValueError):
    """The folder holds a dataset built with other settings."""


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold the dataset folder's lock (``files.take_lock``: released if the holder dies)."""
    try:
        fd = take_lock(out / LOCK_NAME)
    except FileLocked as exc:
        raise DatasetLocked(f"{out}: --out: another `dataset` build (pid {exc.holder}) is writing "
                            "into this folder") from None
    try:
        yield
    finally:
        release_lock(fd, out / LOCK_NAME)


def _remove_leftovers(out: Path) -> None:
    """What a killed build left (call with the lock held): work folders and temporary shards
    (``files.atomic_write``'s ``.<name>.*.tmp``, and older builds' ``.<name>.tmp.npz``)."""
    import shutil

    for left in out.glob(f"{WORK_PREFIX}*"):
        shutil.rmtree(left, ignore_errors=True)
    for pattern in (f".{MANIFEST_NAME}.*.tmp", "shards/.*.tmp", "shards/.*.tmp.npz"):
        for left in out.glob(pattern):
            left.unlink(missing_ok=True)


def _previous_entries(out: Path, cfg: DatasetConfig) -> dict[str, dict]:
    """Source name -> manifest entry of the previous build ({} if there is none or it is damaged:
    the entries are then recounted from the shards). DatasetMismatch if it was built with other
    settings (its shards would be mixed with new ones)."""
    path = out / MANIFEST_NAME
    if not path.is_file():
        return {}
    try:
        manifest = load_manifest(out)
    except ValueError as exc:
        log.warning("%s is damaged (%s): recounting the finished sources from their shards", path, exc)
        return {}
    settings = json.loads(json.dumps(dataclasses.asdict(cfg)))
    if manifest["config"] != settings:
        before = manifest["config"]
        differ = sorted(k for k in set(settings) | set(before) if settings.get(k) != before.get(k))
        raise DatasetMismatch(f"{out}: --out: holds a dataset built with other settings ({', '.join(differ)}); "
                              "resume it with the same settings or give another folder")
    return {e["source"]: e for e in manifest["sources"]}


def _verified(entry: Optional[dict], src: Source, files: Sequence[Path]) -> Optional[dict]:
    """The previous manifest entry of ``src`` if it is the same run (scenario, seed, density)
    and its shards hold the samples it counts (read lazily: one array per shard), else None."""
    import zipfile

    if not entry or (entry.get("scenario"), entry.get("seed"), entry.get("density")) != \
            (src.scenario, src.seed, src.density):
        return None
    try:
        for h, f in zip(HORIZONS, files):
            with np.load(f, allow_pickle=False) as z:
                if len(z["future"]) != entry["samples"][h]:
                    return None
    except (KeyError, TypeError, ValueError, OSError, EOFError, zipfile.BadZipFile):
        return None
    return entry


def build_dataset(sources: Sequence[Source], out: Path, cfg: DatasetConfig = DatasetConfig(),
                  progress: bool = True, splits: Optional[Mapping[str, str]] = None) -> dict:
    """Build (or resume) the dataset of ``sources`` in ``out`` and write ``manifest.json``.

    ``splits``: source name -> split to use instead of :func:`assign_splits` (a perception
    variant of another dataset keeps that dataset's split). A source whose two shards exist
    already is skipped (its manifest entry is kept from the previous manifest when it matches
    the shards, or recounted from them; a shard that cannot be read is built again). Raises
    :class:`DatasetLocked` while another build holds the folder, :class:`DatasetMismatch` if
    it holds a dataset built with other settings. Returns the manifest.
    """
    out = Path(out)
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError("dataset sources must be unique")
    split_of = dict(splits) if splits is not None else assign_splits(sources, cfg.val_fraction, cfg.test_fraction)
    missing = [n for n in names if split_of.get(n) not in SPLITS]
    if missing:
        raise ValueError(f"no split for sources {missing[:3]}")
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        _remove_leftovers(out)
        return _build(sources, out, cfg, progress, split_of)


def _build(sources: Sequence[Source], out: Path, cfg: DatasetConfig, progress: bool,
           split_of: Mapping[str, str]) -> dict:
    """``build_dataset`` with the lock held."""
    from tqdm.auto import tqdm

    previous = _previous_entries(out, cfg)
    entries = []
    t0 = time.perf_counter()
    bar = tqdm(sources, desc="dataset", unit="run", disable=not progress)
    for src in bar:
        bar.set_postfix_str(src.name)
        files = [shard_path(out, src.name, h) for h in HORIZONS]
        entry = None
        if all(f.is_file() for f in files):
            try:
                entry = _verified(previous.get(src.name), src, files) or _recount(src, files)
                log.info("skipping %s (shards present)", src.name)
            except ValueError as exc:
                log.warning("%s: building it again", exc)
        if entry is None:
            entry = build_source(src, out, cfg)
        entries.append({**entry, "split": split_of[src.name]})
        _write(out, entries, cfg, sources, time.perf_counter() - t0)
    bar.close()
    return _write(out, entries, cfg, sources, time.perf_counter() - t0)


def _recount(src: Source, files: Sequence[Path]) -> dict:
    entry = {"source": src.name, "scenario": src.scenario, "seed": src.seed, "density": src.density,
             "samples": {}, "classes": {}}
    for h, f in zip(HORIZONS, files):
        b = TrajectoryBatch.load_npz(f)
        entry["samples"][h] = len(b)
        entry["classes"][h] = {c: int((b.node_class == i).sum()) for i, c in enumerate(CLASSES)}
    return entry


def _write(out: Path, entries: list[dict], cfg: DatasetConfig, sources: Sequence[Source], seconds: float) -> dict:
    counts = {sp: {h: sum(e["samples"][h] for e in entries if e["split"] == sp) for h in HORIZONS} for sp in SPLITS}
    by_class = {sp: {c: sum(e["classes"]["short"].get(c, 0) for e in entries if e["split"] == sp) for c in CLASSES}
                for sp in SPLITS}
    manifest = {
        "format": DATASET_FORMAT,
        "horizons": {h: {"future_dt": dt, "future_steps": n} for h, (dt, n) in HORIZONS.items()},
        "scenarios": sorted({s.scenario for s in sources}),
        "seeds": sorted({s.seed for s in sources}),
        "densities": sorted({str(s.density) for s in sources}),
        "density_unit": "suite level (low/medium/high) or veh/h/lane",
        "traffic": "suite (sumo_uasmpc.scenarios.generate_scenario)",
        "split_by": "scenario and seed",
        "split": {sp: sorted({f"{e['scenario']}:s{e['seed']}" for e in entries if e["split"] == sp}) for sp in SPLITS},
        "counts": counts,
        "short_samples_by_class": by_class,
        "config": dataclasses.asdict(cfg),
        "build_seconds_this_session": round(seconds, 1),
        "build_seconds_total": round(sum(e.get("seconds", 0.0) for e in entries), 1),
        "sources": entries,
        "complete": len(entries) == len(sources),
    }
    return write_manifest(out, manifest)
