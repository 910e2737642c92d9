"""Offline training data for the learned predictors: SUMO runs -> ``TrajectoryBatch`` shards.

A *source* is one SUMO run: a scenario network, a traffic seed (also SUMO's seed and the
perception model's seed) and a density [veh/h/lane]. For each source :func:`build_source`

1. writes the background traffic with :func:`write_dataset_traffic` (xml.etree): the
   scenario's own departures and routes, but the vehicle types re-drawn from a mix of all six
   classes with clearly different behaviour (:data:`DATASET_VTYPES`: sizes, maximum speeds,
   accelerations, driver imperfection, junction impatience), heavy vehicles (truck, bus) only
   on straight-through routes, pedestrians multiplied where the network has crossings;
2. runs SUMO with the bridge (the ego is SUMO-driven, ``controlled=False``, departing at 0 s)
   and records *every* agent of the network at every 0.1 s step (``SumoBridge.all_agents`` and
   the ego's state), with perceived class probabilities from a seeded
   :class:`~sumo_uasmpc.sim.perception.PerceptionModel` (the closed loop's defaults);
3. turns the tracks into samples (``features.samples_from_tracks``: 2 s history, up to 8
   neighbours, future 10 x 0.3 s "short" and 10 x 0.8 s "long"), one sample per agent every
   ``sample_every`` seconds, and writes ``<out>/shards/<source>.<short|long>.npz``
   atomically (temporary file + ``os.replace``).

A source whose two shard files exist is skipped, so an interrupted build resumes where it
stopped (a shard that cannot be read is built again). One writer at a time (a lock file
``<out>/.lock``); a source's temporary files live in ``<out>/.work-*`` and what a killed build
left there is removed on the next start. A damaged manifest or shard read by
:func:`load_manifest` / :func:`load_split` is a ``ValueError`` naming the file. The split is by source group (scenario, seed), never by sample: every density of a
(scenario, seed) lands in the same split (:func:`assign_splits`). ``manifest.json`` lists the
sources, their split, seeds, densities, sample counts per horizon and class, and the settings.

Scenarios are named like ``four_way_priority`` (a default scenario: ``scenario.py``'s network,
its traffic re-typed; no sidewalks, so no pedestrians) or ``suite:LAYOUT[:MANEUVER]`` (a
layout of ``sumo.suite``, generated with ``suite.generate_scenario``; ``four_way_signalized``
has sidewalks and crossings, so pedestrians). ``--suite FILE`` takes the scenarios of a suite
file (each entry's layout and manoeuvre; densities and seeds come from the command line).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import random
import re
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from sumo_uasmpc.files import FileLocked, release_lock, take_lock, write_bytes
from sumo_uasmpc.prediction.features import FeatureConfig, SceneTracks, TrajectoryBatch, samples_from_tracks
from sumo_uasmpc.types import CLASSES, AgentState, EgoState

__all__ = [
    "DATASET_VTYPES",
    "HORIZONS",
    "MANIFEST_NAME",
    "DatasetConfig",
    "DatasetLocked",
    "Source",
    "assign_splits",
    "build_dataset",
    "build_source",
    "load_manifest",
    "load_split",
    "record_tracks",
    "write_dataset_traffic",
]

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".lock"
#: Prefix of a source's temporary folder inside the dataset folder.
WORK_PREFIX = ".work-"
DATASET_FORMAT = 1
#: Horizon name -> (future dt [s], future steps): the paper's 3 s and 8 s horizons.
HORIZONS: dict[str, tuple[float, int]] = {"short": (0.3, 10), "long": (0.8, 10)}
SPLITS: tuple[str, ...] = ("train", "val", "test")

#: Vehicle and person types of the dataset traffic (SUMO Krauss). Sizes [m], accel/decel
#: [m/s^2], maxSpeed [m/s], speedFactor/speedDev (mean and spread of the desired speed as a
#: fraction of the limit), sigma (driver imperfection), jmTimegapMinor [s] (gap a yielding
#: driver accepts), impatience. The classes differ clearly: trucks and buses are long, slow to
#: accelerate and below the limit; motorcycles accelerate hard and ride above it; bicycles
#: ride at ~5 m/s; pedestrians walk on sidewalks and crossings at ~1.3 m/s.
DATASET_VTYPES: dict[str, dict[str, str]] = {
    "car": {"vClass": "passenger", "length": "4.5", "width": "1.8", "minGap": "2.5", "accel": "2.6",
            "decel": "4.5", "emergencyDecel": "9", "maxSpeed": "50", "speedFactor": "1.0", "speedDev": "0.1",
            "sigma": "0.5", "jmTimegapMinor": "1.5", "impatience": "0.2"},
    "truck": {"vClass": "truck", "length": "12", "width": "2.5", "minGap": "3", "accel": "1.0", "decel": "3.5",
              "emergencyDecel": "7", "maxSpeed": "22", "speedFactor": "0.85", "speedDev": "0.05",
              "sigma": "0.3", "jmTimegapMinor": "3", "impatience": "0"},
    "bus": {"vClass": "bus", "length": "12", "width": "2.5", "minGap": "3", "accel": "1.1", "decel": "3.5",
            "emergencyDecel": "7", "maxSpeed": "20", "speedFactor": "0.8", "speedDev": "0.05", "sigma": "0.2",
            "jmTimegapMinor": "3", "impatience": "0"},
    "motorcycle": {"vClass": "motorcycle", "length": "2.2", "width": "0.9", "minGap": "1.5", "accel": "4.5",
                   "decel": "7", "emergencyDecel": "10", "maxSpeed": "40", "speedFactor": "1.15",
                   "speedDev": "0.15", "sigma": "0.7", "jmTimegapMinor": "1", "impatience": "0.6"},
    "bicycle": {"vClass": "bicycle", "length": "1.8", "width": "0.65", "minGap": "0.5", "accel": "1.0",
                "decel": "3", "emergencyDecel": "7", "maxSpeed": "5.5", "speedFactor": "1.0", "speedDev": "0.15",
                "sigma": "0.6", "jmTimegapMinor": "2", "impatience": "0.3"},
    "pedestrian": {"vClass": "pedestrian", "length": "0.3", "width": "0.5", "minGap": "0.25",
                   "maxSpeed": "1.3", "speedDev": "0.15"},
}
#: Class shares of vehicles on straight-through routes and on turning routes (heavy vehicles
#: only go straight: turning 12 m vehicles make SUMO's junction model produce contacts).
MIX_STRAIGHT: dict[str, float] = {"car": 0.36, "truck": 0.14, "bus": 0.10, "motorcycle": 0.18, "bicycle": 0.22}
MIX_TURN: dict[str, float] = {"car": 0.45, "motorcycle": 0.25, "bicycle": 0.30}
#: Motorways (no bicycles allowed): mainline and ramp traffic.
MIX_MOTORWAY_STRAIGHT: dict[str, float] = {"car": 0.55, "truck": 0.2, "bus": 0.07, "motorcycle": 0.18}
MIX_MOTORWAY_MERGE: dict[str, float] = {"car": 0.75, "motorcycle": 0.25}
#: Each person of the scenario's traffic walks this many times (copies shifted in time).
PEDESTRIAN_COPIES = 2
PEDESTRIAN_SHIFT = 7.3  # [s] between copies


@dataclass(frozen=True)
class Source:
    """One SUMO run of the dataset: scenario name (see the module docstring), seed (traffic,
    SUMO and perception), density [veh/h/lane]."""

    scenario: str
    seed: int
    density: float

    @property
    def name(self) -> str:
        """File-name-safe id ``<scenario>-d<density>-s<seed>``."""
        scen = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.scenario)
        return f"{scen}-d{self.density:g}-s{self.seed}"

    @property
    def group(self) -> tuple[str, int]:
        """The split unit: (scenario, seed)."""
        return (self.scenario, self.seed)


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
        numbers = (self.duration or 1.0, self.warmup, self.sample_every, self.val_fraction, self.test_fraction)
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("DatasetConfig: duration, warmup, sample_every and the fractions must be finite")
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"DatasetConfig.duration must be > 0 s, got {self.duration}")
        if not self.sample_every > 0 or self.warmup < 0 or self.min_future < 1:
            raise ValueError("DatasetConfig: sample_every must be > 0, warmup >= 0, min_future >= 1")
        if not (0 <= self.val_fraction < 1 and 0 <= self.test_fraction < 1
                and self.val_fraction + self.test_fraction < 1):
            raise ValueError("DatasetConfig: val_fraction and test_fraction must be in [0, 1) with sum < 1")


# ----------------------------------------------------------------------------- traffic


def write_dataset_traffic(in_routes: Path, out: Path, seed: int, has_crossings: bool,
                          motorway: bool = False) -> dict[str, int]:
    """Rewrite a scenario's route file ``in_routes`` into ``out`` with the dataset class mix.

    Keeps every route, departure time and person walk; replaces the vTypes by
    :data:`DATASET_VTYPES`; re-draws each vehicle's type (seeded) from :data:`MIX_STRAIGHT` if
    its route id names a straight movement, else :data:`MIX_TURN` (``motorway``: the
    bicycle-free :data:`MIX_MOTORWAY_STRAIGHT` / :data:`MIX_MOTORWAY_MERGE`); with ``has_crossings``
    every person walks :data:`PEDESTRIAN_COPIES` times (copies ``PEDESTRIAN_SHIFT`` s apart).
    Written atomically; returns the count per class.
    """
    rng = random.Random(f"dataset-traffic|{seed}")
    root = ET.parse(in_routes).getroot()
    for el in list(root):
        if el.tag in ("vType", "vTypeDistribution"):
            root.remove(el)
    types = [ET.Element("vType", {"id": cls, **attrs}) for cls, attrs in DATASET_VTYPES.items()]
    items: list[tuple[float, int, str, ET.Element]] = []
    counts = {c: 0 for c in CLASSES}
    for el in list(root):
        if el.tag not in ("vehicle", "person", "trip", "flow"):
            continue
        root.remove(el)
        if el.tag == "person":
            if not has_crossings:
                continue
            for k in range(PEDESTRIAN_COPIES):
                cp = ET.fromstring(ET.tostring(el))
                t = float(cp.get("depart", "0")) + k * PEDESTRIAN_SHIFT
                cp.set("id", f"{el.get('id')}.c{k}")
                cp.set("depart", f"{t:.1f}")
                cp.set("type", "pedestrian")
                items.append((t, 1, cp.get("id"), cp))
                counts["pedestrian"] += 1
            continue
        route = el.get("route", "")
        straight = "straight" in route
        if motorway:
            mix = MIX_MOTORWAY_STRAIGHT if straight else MIX_MOTORWAY_MERGE
        else:
            mix = MIX_STRAIGHT if straight else MIX_TURN
        cls = rng.choices(list(mix), weights=list(mix.values()))[0]
        el.set("type", cls)
        if cls in ("bicycle", "truck", "bus"):
            el.set("departSpeed", "desired")  # "max" would insert a bicycle at the road's limit
        items.append((float(el.get("depart", "0")), 0, el.get("id", ""), el))
        counts[cls] += 1
    for i, t in enumerate(types):
        root.insert(i, t)
    for _t, _k, _id, el in sorted(items, key=lambda x: (x[0], x[1], x[2])):
        root.append(el)  # SUMO wants departures sorted
    root.insert(0, ET.Comment(f" dataset traffic (sumo_uasmpc.datasets.recording) from {Path(in_routes).name}, "
                              f"seed {seed}: {counts} "))
    ET.indent(root, space="    ")
    write_bytes(Path(out), ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n")
    return counts


def _scenario_for(source: Source, work: Path):
    """(Scenario with the dataset traffic, per-class vehicle counts) of ``source``, files in ``work``."""
    from sumo_uasmpc import scenarios as scn
    from sumo_uasmpc.scenarios.layouts import LAYOUTS, build_layout

    work.mkdir(parents=True, exist_ok=True)
    if source.scenario.startswith("suite:"):
        parts = source.scenario.split(":")
        layout = parts[1]
        if layout not in LAYOUTS:
            raise scn.ScenarioError("<dataset>", "scenarios", f"unknown suite layout {layout!r}; "
                                    f"choose one of {sorted(LAYOUTS)}")
        maneuver = parts[2] if len(parts) > 2 else LAYOUTS[layout].maneuvers[0]
        spec = scn.ScenarioSpec(layout, maneuver, float(source.density), int(source.seed))
        base = scn.generate_scenario(spec, work / "scenario", overwrite=True)
        built = build_layout(layout)
        crossings, motorway = bool(built.crossings), LAYOUTS[layout].family == "motorway"
        routes_in = base.route_files[0]
    else:
        folder = scn.default_scenario_dir(source.scenario)
        base = scn.load_scenario_dir(folder)
        routes_in = scn.write_traffic(folder, work / "default.rou.xml", float(source.density), int(source.seed))
        crossings = motorway = False
    routes = work / "dataset.rou.xml"
    counts = write_dataset_traffic(routes_in, routes, source.seed, crossings, motorway)
    return dataclasses.replace(base, route_files=(routes,), density_veh_h_lane=float(source.density)), counts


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
    Returns the manifest entry (counts per horizon and class, seconds, traffic mix)."""
    import time

    t0 = time.perf_counter()
    shards = Path(out) / "shards"
    # temporary files inside the dataset folder, never in the system's (see the module docstring)
    with tempfile.TemporaryDirectory(prefix=f"{WORK_PREFIX}{source.name}-", dir=out) as tmp:
        scenario, traffic = _scenario_for(source, Path(tmp))
        duration = cfg.duration if cfg.duration is not None else scenario.ego_depart + scenario.time_limit
        tracks = record_tracks(scenario, source.seed, duration, cfg)
    stride = max(1, int(round(cfg.sample_every / cfg.feature.obs_dt)))
    first = int(math.ceil(cfg.warmup / cfg.feature.obs_dt))
    steps = range(first, tracks.steps, stride)
    entry = {"source": source.name, "scenario": source.scenario, "seed": source.seed, "density": source.density,
             "agents": len(tracks.agent_ids), "traffic": traffic, "samples": {}, "classes": {}}
    shards.mkdir(parents=True, exist_ok=True)
    for hname, (fdt, fsteps) in HORIZONS.items():
        batch = samples_from_tracks(tracks, fdt, fsteps, cfg.feature, steps=steps, min_future=cfg.min_future)
        _save_batch(batch, shards / f"{source.name}.{hname}.npz")
        entry["samples"][hname] = len(batch)
        entry["classes"][hname] = {c: int((batch.node_class == i).sum()) for i, c in enumerate(CLASSES)}
    entry["seconds"] = round(time.perf_counter() - t0, 2)
    return entry


class DatasetLocked(RuntimeError):
    """Another ``dataset`` build writes into the same folder."""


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
    """What a killed build left (call with the lock held): work folders and temporary shards."""
    import shutil

    for left in out.glob(f"{WORK_PREFIX}*"):
        shutil.rmtree(left, ignore_errors=True)
    for left in out.glob("shards/.*.tmp.npz"):
        left.unlink(missing_ok=True)


def _previous_entries(out: Path) -> dict[str, dict]:
    """Source name -> manifest entry of the previous build ({} if there is none or it is damaged:
    the entries are then recounted from the shards)."""
    path = out / MANIFEST_NAME
    if not path.is_file():
        return {}
    try:
        return {e["source"]: e for e in load_manifest(out)["sources"]}
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("%s is damaged (%s): recounting the finished sources from their shards", path, exc)
        return {}


def _save_batch(batch: TrajectoryBatch, path: Path) -> None:
    """``batch.save_npz`` to a temporary sibling, then ``os.replace`` (readers never see a part)."""
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    batch.save_npz(tmp)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- splits + build


def assign_splits(sources: Sequence[Source], val_fraction: float = 0.2, test_fraction: float = 0.2) -> dict[str, str]:
    """Source name -> 'train' | 'val' | 'test', by (scenario, seed) group, never by sample.

    Per scenario its seeds are sorted and rotated by the scenario's index, then the first
    ``round(test_fraction * n)`` (at least 1 if n >= 3) go to test, the next
    ``round(val_fraction * n)`` (at least 1 if n >= 3) to val, the rest to train; so every
    scenario is in every split and all densities of one (scenario, seed) share a split.
    """
    scenarios = sorted({s.scenario for s in sources})
    group_split: dict[tuple[str, int], str] = {}
    for i, scen in enumerate(scenarios):
        seeds = sorted({s.seed for s in sources if s.scenario == scen})
        n = len(seeds)
        rot = i % n
        seeds = seeds[rot:] + seeds[:rot]
        n_test = max(1 if n >= 3 and test_fraction > 0 else 0, int(round(test_fraction * n)))
        n_val = max(1 if n >= 3 and val_fraction > 0 else 0, int(round(val_fraction * n)))
        n_test, n_val = min(n_test, n - 1), min(n_val, max(n - 1 - n_test, 0))
        for j, seed in enumerate(seeds):
            group_split[(scen, seed)] = "test" if j < n_test else "val" if j < n_test + n_val else "train"
    return {s.name: group_split[s.group] for s in sources}


def build_dataset(sources: Sequence[Source], out: Path, cfg: DatasetConfig = DatasetConfig(),
                  progress: bool = True) -> dict:
    """Build (or resume) the dataset of ``sources`` in ``out`` and write ``manifest.json``.

    A source whose two shards exist already is skipped (its manifest entry is kept from the
    previous manifest, or recounted from the shards). Returns the manifest.
    """
    out = Path(out)
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError("dataset sources must be unique")
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        _remove_leftovers(out)
        return _build(sources, out, cfg, progress)


def _build(sources: Sequence[Source], out: Path, cfg: DatasetConfig, progress: bool) -> dict:
    """``build_dataset`` with the lock held."""
    from tqdm.auto import tqdm

    previous = _previous_entries(out)
    splits = assign_splits(sources, cfg.val_fraction, cfg.test_fraction)
    entries = []
    bar = tqdm(sources, desc="dataset", unit="run", disable=not progress)
    for src in bar:
        bar.set_postfix_str(src.name)
        files = [out / "shards" / f"{src.name}.{h}.npz" for h in HORIZONS]
        entry = None
        if all(f.is_file() for f in files):
            try:
                entry = previous.get(src.name) or _recount(src, files)
                log.info("skipping %s (shards present)", src.name)
            except ValueError as exc:
                log.warning("%s: building it again", exc)
        if entry is None:
            entry = build_source(src, out, cfg)
        entries.append({**entry, "split": splits[src.name]})
        _write_manifest(out, entries, cfg, sources)
    bar.close()
    return _write_manifest(out, entries, cfg, sources)


def _recount(src: Source, files: Sequence[Path]) -> dict:
    entry = {"source": src.name, "scenario": src.scenario, "seed": src.seed, "density": src.density,
             "samples": {}, "classes": {}}
    for h, f in zip(HORIZONS, files):
        b = TrajectoryBatch.load_npz(f)
        entry["samples"][h] = len(b)
        entry["classes"][h] = {c: int((b.node_class == i).sum()) for i, c in enumerate(CLASSES)}
    return entry


def _write_manifest(out: Path, entries: list[dict], cfg: DatasetConfig, sources: Sequence[Source]) -> dict:
    counts = {sp: {h: sum(e["samples"][h] for e in entries if e["split"] == sp) for h in HORIZONS} for sp in SPLITS}
    manifest = {
        "format": DATASET_FORMAT,
        "horizons": {h: {"future_dt": dt, "future_steps": n} for h, (dt, n) in HORIZONS.items()},
        "scenarios": sorted({s.scenario for s in sources}),
        "seeds": sorted({s.seed for s in sources}),
        "densities": sorted({s.density for s in sources}),
        "density_unit": "veh/h/lane",
        "split_by": "scenario and seed",
        "split": {sp: sorted({f"{e['scenario']}:s{e['seed']}" for e in entries if e["split"] == sp}) for sp in SPLITS},
        "counts": counts,
        "config": dataclasses.asdict(cfg),
        "sources": entries,
        "complete": len(entries) == len(sources),
    }
    write_bytes(out / MANIFEST_NAME, json.dumps(manifest, indent=2).encode() + b"\n")
    return manifest


def load_manifest(data_dir: Path) -> dict:
    """The manifest of a dataset folder; FileNotFoundError naming it if absent."""
    path = Path(data_dir) / MANIFEST_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no dataset manifest at {path} (build it with `sumo-uasmpc dataset`)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or bad UTF-8
        raise ValueError(f"{path}: not a readable dataset manifest ({' '.join(str(exc).split())[:200]})") from None
    ok = (isinstance(manifest, dict) and isinstance(manifest.get("sources"), list)
          and isinstance(manifest.get("config"), dict) and isinstance(manifest["config"].get("feature"), dict)
          and all(isinstance(e, dict) and isinstance(e.get("source"), str) and e.get("split") in SPLITS
                  and isinstance(e.get("samples"), dict) for e in manifest["sources"]))
    if not ok:
        raise ValueError(f"{path}: not a dataset manifest written by `sumo-uasmpc dataset`")
    return manifest


def load_split(data_dir: Path, split: str, horizon: str) -> TrajectoryBatch:
    """All samples of ``split`` ('train' | 'val' | 'test') at ``horizon`` ('short' | 'long') of
    the dataset in ``data_dir``, concatenated in manifest order. ValueError if there are none."""
    if split not in SPLITS or horizon not in HORIZONS:
        raise ValueError(f"split must be one of {SPLITS} and horizon one of {tuple(HORIZONS)}, "
                         f"got {split!r}, {horizon!r}")
    manifest = load_manifest(data_dir)
    files = [Path(data_dir) / "shards" / f"{e['source']}.{horizon}.npz"
             for e in manifest["sources"] if e["split"] == split and e["samples"].get(horizon, 0) > 0]
    if not files:
        raise ValueError(f"{data_dir}: no {split} samples for the {horizon} horizon")
    return TrajectoryBatch.concat([TrajectoryBatch.load_npz(f) for f in files])
