"""The predictor dataset: traffic rewrite, split by (scenario, seed), SUMO-built shards, resume."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.datasets.recording import (
    DATASET_VTYPES,
    HORIZONS,
    MANIFEST_NAME,
    DatasetConfig,
    Source,
    assign_splits,
    build_dataset,
    load_manifest,
    load_split,
    write_dataset_traffic,
)
from sumo_uasmpc.prediction.features import FeatureConfig, TrajectoryBatch
from sumo_uasmpc.types import CLASSES

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- no SUMO


def test_dataset_traffic_keeps_departures_and_mixes_all_vehicle_classes(tmp_path):
    src = ROOT / "networks" / "four_way_priority" / "traffic.rou.xml"
    out = tmp_path / "ds.rou.xml"
    counts = write_dataset_traffic(src, out, seed=3, has_crossings=False)
    before = ET.parse(src).getroot()
    after = ET.parse(out).getroot()
    assert {v.get("id") for v in after.iter("vType")} == set(DATASET_VTYPES)
    veh_in = {v.get("id"): v for v in before.iter("vehicle")}
    veh_out = {v.get("id"): v for v in after.iter("vehicle")}
    assert veh_in.keys() == veh_out.keys()
    for vid, v in veh_out.items():  # same route and departure, type re-drawn
        assert v.get("route") == veh_in[vid].get("route") and v.get("depart") == veh_in[vid].get("depart")
        if v.get("type") in ("truck", "bus"):
            assert "straight" in v.get("route"), vid  # heavy vehicles never turn
    departs = [float(v.get("depart")) for v in after.iter("vehicle")]
    assert departs == sorted(departs)
    assert sum(counts.values()) == len(veh_out) and counts["pedestrian"] == 0
    for cls in ("car", "motorcycle", "bicycle", "truck"):
        assert counts[cls] > 0, counts
    # the classes differ clearly in what SUMO lets them do
    limit = 13.89  # [m/s] the default scenarios' speed limit: desired speed = min(maxSpeed, factor * limit)
    speed = {c: min(float(a["maxSpeed"]), float(a.get("speedFactor", 1)) * limit) for c, a in DATASET_VTYPES.items()}
    assert speed["pedestrian"] < speed["bicycle"] < speed["bus"] < speed["car"] < speed["motorcycle"]
    accel = {c: float(a["accel"]) for c, a in DATASET_VTYPES.items() if "accel" in a}
    assert accel["truck"] < accel["car"] < accel["motorcycle"]
    # deterministic
    write_dataset_traffic(src, tmp_path / "again.rou.xml", seed=3, has_crossings=False)
    assert (tmp_path / "again.rou.xml").read_bytes() == out.read_bytes()


def test_split_is_by_scenario_and_seed_never_by_sample():
    sources = [Source(s, seed, d) for s in ("a", "b", "c") for seed in range(5) for d in (100.0, 200.0)]
    split = assign_splits(sources, 0.2, 0.2)
    by_group: dict = {}
    for src in sources:
        by_group.setdefault(src.group, set()).add(split[src.name])
    assert all(len(v) == 1 for v in by_group.values())  # every density of a group: one split
    for scen in ("a", "b", "c"):  # each scenario has a train, a val and a test seed
        got = sorted(split[s.name] for s in sources if s.scenario == scen and s.density == 100.0)
        assert got == ["test", "train", "train", "train", "val"]
    # scenarios rotate: not the same seed held out everywhere
    test_seeds = {s.scenario: s.seed for s in sources if split[s.name] == "test"}
    assert len(set(test_seeds.values())) > 1


# ----------------------------------------------------------------------------- SUMO


CFG = DatasetConfig(duration=30.0, warmup=3.0, sample_every=0.5)
SOURCES = [Source("four_way_priority", seed, 400.0) for seed in (0, 1, 2)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dataset")
    build_dataset(SOURCES, out, CFG, progress=False)
    return out


@pytest.mark.sumo
def test_dataset_shards_have_the_contract_shapes(dataset):
    manifest = load_manifest(dataset)
    assert manifest["complete"] and manifest["seeds"] == [0, 1, 2] and manifest["densities"] == [400.0]
    f = FeatureConfig()
    for hname, (fdt, steps) in HORIZONS.items():
        for entry in manifest["sources"]:
            batch = TrajectoryBatch.load_npz(dataset / "shards" / f"{entry['source']}.{hname}.npz")
            b = len(batch)
            assert b == entry["samples"][hname] > 50
            assert batch.node_hist.shape == (b, f.hist_len, 8)
            assert batch.nbr_hist.shape == (b, f.max_neighbours, f.hist_len, 8)
            assert batch.node_probs.shape == (b, f.hist_len, len(CLASSES))
            assert batch.future.shape == (b, steps, 2) and batch.future_dt == fdt and batch.hist_dt == 0.2
            assert batch.node_valid[:, -1].all() and batch.future_valid.any(1).all()
            # perceived probabilities: distributions where observed, noisy (not all one-hot)
            p = batch.node_probs[batch.node_valid]
            np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-5)
            assert (p.max(-1) < 0.99).mean() > 0.2
            # the first future step is a plausible displacement (< 20 m/s)
            v = np.linalg.norm(batch.future[:, 0], axis=-1)[batch.future_valid[:, 0]]
            assert v.max() < 20.0 * fdt
            # the SUMO-driven traffic is mixed: several classes are nodes
            assert len(np.unique(batch.node_class)) >= 3
    counts = {sp: sum(e["samples"]["short"] for e in manifest["sources"] if e["split"] == sp)
              for sp in ("train", "val", "test")}
    assert counts == {sp: manifest["counts"][sp]["short"] for sp in counts}


@pytest.mark.sumo
def test_dataset_split_by_source_and_load_split(dataset):
    manifest = load_manifest(dataset)
    splits = {e["source"]: e["split"] for e in manifest["sources"]}
    assert sorted(splits.values()) == ["test", "train", "val"]  # 3 seeds -> one each
    for split in ("train", "val", "test"):
        (name,) = [s for s, sp in splits.items() if sp == split]
        own = TrajectoryBatch.load_npz(dataset / "shards" / f"{name}.short.npz")
        got = load_split(dataset, split, "short")
        assert len(got) == len(own)
        np.testing.assert_array_equal(got.origin, own.origin)  # exactly that source's samples
    with pytest.raises(ValueError, match="horizon"):
        load_split(dataset, "train", "medium")


@pytest.mark.sumo
def test_dataset_resumes_and_rebuilds_only_missing_shards(dataset):
    shards = sorted((dataset / "shards").glob("*.npz"))
    assert len(shards) == 2 * len(SOURCES)
    stamps = {p: p.stat().st_mtime_ns for p in shards}
    manifest_before = json.loads((dataset / MANIFEST_NAME).read_text())
    missing = dataset / "shards" / f"{SOURCES[1].name}.long.npz"
    missing.unlink()
    (dataset / "shards" / f".{SOURCES[1].name}.long.tmp.npz").write_bytes(b"partial")  # a crashed write
    build_dataset(SOURCES, dataset, CFG, progress=False)
    assert missing.is_file()
    for p, t in stamps.items():
        if p.name.startswith(SOURCES[1].name):
            continue
        assert p.stat().st_mtime_ns == t, f"{p.name} was rebuilt"
    after = json.loads((dataset / MANIFEST_NAME).read_text())
    assert after["counts"] == manifest_before["counts"]  # the same seed gives the same samples
    rebuilt = TrajectoryBatch.load_npz(missing)
    assert len(rebuilt) == [e for e in after["sources"] if e["source"] == SOURCES[1].name][0]["samples"]["long"]
    assert not (dataset / "shards" / f".{SOURCES[1].name}.long.tmp.npz").exists()  # replaced into place
