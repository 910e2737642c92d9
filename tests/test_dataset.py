"""The predictor dataset: suite sources, split by (scenario, seed), SUMO-built shards, resume,
perception variants of a split."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.datasets.recording import DatasetConfig, DatasetMismatch, build_dataset
from sumo_uasmpc.datasets.sources import Source, assign_splits, sources_from_suite
from sumo_uasmpc.datasets.store import HORIZONS, MANIFEST_NAME, load_manifest, load_split
from sumo_uasmpc.prediction.features import FeatureConfig, TrajectoryBatch
from sumo_uasmpc.types import CLASSES

ROOT = Path(__file__).resolve().parent.parent
SUITE = ROOT / "configs" / "suites" / "standard.yaml"


# ----------------------------------------------------------------------------- no SUMO


def test_suite_sources_cover_every_entry_and_refuse_the_suites_own_seeds():
    sources = sources_from_suite(SUITE, [1000, 1001])
    layouts = {s.layout for s in sources}
    assert layouts == {"four_way_priority", "four_way_signalized", "t_junction", "roundabout", "arterial",
                       "highway_merge"}
    assert len(sources) == 48 * 2 and {s.density for s in sources} == {"low", "medium", "high"}
    assert len({s.name for s in sources}) == len(sources)
    with pytest.raises(ValueError, match=r"seeds \[101\] are scenario seeds"):
        sources_from_suite(SUITE, [101, 1000])
    with pytest.raises(ValueError, match="LAYOUT:MANEUVER"):
        Source("four_way_priority", 1000, "low")


def test_split_is_by_scenario_and_seed_never_by_sample():
    sources = [Source(f"{s}:left", seed, d) for s in ("a", "b", "c") for seed in range(5) for d in ("low", "high")]
    split = assign_splits(sources, 0.2, 0.2)
    by_group: dict = {}
    for src in sources:
        by_group.setdefault(src.group, set()).add(split[src.name])
    assert all(len(v) == 1 for v in by_group.values())  # every density of a group: one split
    for scen in ("a:left", "b:left", "c:left"):  # each scenario has a train, a val and a test seed
        got = sorted(split[s.name] for s in sources if s.scenario == scen and s.density == "low")
        assert got == ["test", "train", "train", "train", "val"]
    # scenarios rotate: not the same seed held out everywhere
    test_seeds = {s.scenario: s.seed for s in sources if split[s.name] == "test"}
    assert len(set(test_seeds.values())) > 1


def test_dataset_config_numbers_are_finite_and_bounded():
    for bad in ({"warmup": float("nan")}, {"sample_every": float("inf")}, {"duration": 1e9}, {"warmup": -1.0},
                {"perception_noise": 1.5}, {"perception_noise": float("nan")}, {"perception_correlation": float("inf")},
                {"val_fraction": float("nan")}, {"val_fraction": 0.6, "test_fraction": 0.5}):
        with pytest.raises(ValueError, match="DatasetConfig"):
            DatasetConfig(**bad)


def test_a_damaged_or_foreign_manifest_is_one_error_naming_the_file(tmp_path):
    path = tmp_path / MANIFEST_NAME
    for text, needle in (("{not json", "not a readable dataset manifest"),
                         (json.dumps({"format": 1, "sources": []}), "dataset format 1 is not this code's"),
                         (json.dumps({"format": 2, "sources": "all"}), "not a dataset manifest"),
                         (json.dumps({"sources": [], "config": {"feature": {}}}), "not a dataset manifest")):
        path.write_text(text)
        with pytest.raises(ValueError, match=needle) as info:
            load_manifest(tmp_path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)


# ----------------------------------------------------------------------------- SUMO


CFG = DatasetConfig(duration=30.0, warmup=3.0, sample_every=0.5)
SOURCES = [Source("four_way_signalized:left", seed, 400.0) for seed in (1000, 1001, 1002)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dataset")
    build_dataset(SOURCES, out, CFG, progress=False)
    return out


@pytest.mark.sumo
def test_dataset_shards_have_the_contract_shapes(dataset):
    manifest = load_manifest(dataset)
    assert manifest["complete"] and manifest["seeds"] == [1000, 1001, 1002] and manifest["densities"] == ["400.0"]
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
            # the suite's own traffic: its class mix, pedestrians on the crossings
            assert len(np.unique(batch.node_class)) >= 2 and CLASSES.index("pedestrian") in batch.node_class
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
    leftover = dataset / "shards" / f".{SOURCES[1].name}.long.npz.k3x9q.tmp"
    leftover.write_bytes(b"partial")  # what a killed write leaves behind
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
    assert not leftover.exists()  # cleaned up


@pytest.mark.sumo
def test_dataset_resume_recounts_a_damaged_manifest_rebuilds_a_damaged_shard_and_refuses_other_settings(dataset):
    before = load_manifest(dataset)
    damaged = dataset / "shards" / f"{SOURCES[2].name}.short.npz"
    stamps = {p: p.stat().st_mtime_ns for p in (dataset / "shards").glob("*.npz")
              if not p.name.startswith(SOURCES[2].name)}
    damaged.write_bytes(b"PK\x03\x04 truncated")
    (dataset / MANIFEST_NAME).write_text("{not json")
    (dataset / ".work-killed-build").mkdir()  # what a killed build leaves
    build_dataset(SOURCES, dataset, CFG, progress=False)
    after = load_manifest(dataset)
    assert after["counts"] == before["counts"] and after["complete"]
    assert len(TrajectoryBatch.load_npz(damaged)) == before["sources"][2]["samples"]["short"]  # built again
    for p, t in stamps.items():  # the others were recounted, not simulated again
        assert p.stat().st_mtime_ns == t, f"{p.name} was rebuilt"
    assert sorted(p.name for p in dataset.iterdir()) == [MANIFEST_NAME, "shards"]  # no lock, no work folder
    with pytest.raises(DatasetMismatch, match="perception_noise"):
        build_dataset(SOURCES, dataset, dataclasses.replace(CFG, perception_noise=0.0), progress=False)
    assert load_manifest(dataset) == after


@pytest.mark.sumo
def test_perception_variant_keeps_the_split_and_the_motion_and_changes_only_the_probabilities(dataset, tmp_path):
    from sumo_uasmpc.cli import main

    out = tmp_path / "noise0"
    assert main(["dataset", "--like", str(dataset), "--splits", "test", "--perception-noise", "0",
                 "--out", str(out), "--quiet"]) == 0
    base, variant = load_manifest(dataset), load_manifest(out)
    assert [e["source"] for e in variant["sources"]] == [e["source"] for e in base["sources"] if e["split"] == "test"]
    assert variant["config"]["perception_noise"] == 0.0 and variant["config"]["warmup"] == base["config"]["warmup"]
    a, b = load_split(dataset, "test", "short"), load_split(out, "test", "short")
    np.testing.assert_array_equal(a.node_hist, b.node_hist)  # the same SUMO run
    np.testing.assert_array_equal(a.future, b.future)
    p = b.node_probs[b.node_valid]
    assert np.all((p == 0) | (p == 1)) and not np.array_equal(a.node_probs, b.node_probs)  # one-hot now


@pytest.mark.sumo
def test_one_split_built_alone_is_the_full_builds_split(dataset, tmp_path):
    from sumo_uasmpc.cli import main

    out = tmp_path / "test_only"
    assert main(["dataset", "--scenarios", "four_way_signalized:left", "--seeds", "1000-1002", "--densities", "400",
                 "--duration", "30", "--warmup", "3", "--sample-every", "0.5", "--splits", "test",
                 "--out", str(out), "--quiet"]) == 0
    base, alone = load_manifest(dataset), load_manifest(out)
    assert [(e["source"], e["split"]) for e in alone["sources"]] == \
        [(e["source"], e["split"]) for e in base["sources"] if e["split"] == "test"]
    for h in ("short", "long"):
        a, b = load_split(dataset, "test", h), load_split(out, "test", h)
        np.testing.assert_array_equal(a.future, b.future)
        np.testing.assert_array_equal(a.node_probs, b.node_probs)


@pytest.mark.sumo
def test_load_split_draws_a_seeded_share_of_every_shard(dataset):
    full = load_split(dataset, "train", "long")
    part = load_split(dataset, "train", "long", max_samples=len(full) // 2, seed=3)
    again = load_split(dataset, "train", "long", max_samples=len(full) // 2, seed=3)
    assert abs(len(part) - len(full) // 2) <= 2 and np.array_equal(part.origin, again.origin)
