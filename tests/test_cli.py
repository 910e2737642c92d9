"""The command line: a run on a network nobody here wrote, and bad input (exit 2, nothing written)."""

import json
from pathlib import Path

import pytest

from sumo_uasmpc.cli import EXIT_BAD_INPUT, _edge_values_attached, main

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = str(ROOT / "configs" / "default.yaml")


def _sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("SUMO_UASMPC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _bad_net(tmp_path: Path) -> Path:
    bad = tmp_path / "broken.net.xml"
    bad.write_text("<net><edge id='a'")
    return bad


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", DEFAULT, "--set", "planner.p=1.5"], "planner.p"),
        (["run", DEFAULT, "--set", "planner.alpha=0"], "planner.alpha"),
        (["run", DEFAULT, "--set", "planner.bogus=1"], "planner.bogus: unknown key"),
        (["run", DEFAULT, "--set", "scenario.name=nowhere"], "nowhere"),
        (["run", "missing.yaml"], "missing.yaml"),
        (["run", "--net", "missing.net.xml", "--ego-from", "a", "--ego-to", "b"], "missing.net.xml"),
        (["run", "--ego-from", "a"], "--net"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(argv, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(argv + ["--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not out.exists()


def test_edge_ids_may_start_with_a_dash():
    assert _edge_values_attached(["run", "--ego-from", "-1#0", "--ego-to", "-2", "--quiet"]) == \
        ["run", "--ego-from=-1#0", "--ego-to=-2", "--quiet"]
    # plain ids, a missing value before another option and other options are left alone
    assert _edge_values_attached(["--ego-from", "a", "--ego-to", "--quiet", "--set", "-x"]) == \
        ["--ego-from", "a", "--ego-to", "--quiet", "--set", "-x"]


@pytest.mark.sumo
def test_bad_networks_and_edges(tmp_path, capsys):
    cross = _sumo_home() / "tools" / "game" / "cross" / "cross.net.xml"
    cases = [
        (["--net", str(_bad_net(tmp_path)), "--ego-from", "a", "--ego-to", "b"], "broken.net.xml"),
        (["--net", str(cross), "--ego-from", "nope", "--ego-to", "2fo"], "nope"),
        # an edge id with a leading dash (OSM's reverse ways) is a value, not an option
        (["--net", str(cross), "--ego-from", "-8034799#3", "--ego-to", "2fo"], "'-8034799#3'"),
        # 1fo leaves the network at node 1: nothing can be reached from it
        (["--net", str(cross), "--ego-from", "1fo", "--ego-to", "2fo"], "1fo"),
        (["--net", str(cross), "--ego-from", "1fi", "--ego-to", "2fo", "--density", "-3"], "density"),
    ]
    for args, needle in cases:
        out = tmp_path / "out"
        assert main(["run", *args, "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT, args
        err = capsys.readouterr().err
        assert needle in err, (args, err)
        assert not out.exists()


@pytest.mark.sumo
def test_run_on_a_network_shipped_with_sumo(tmp_path, capsys):
    cross = _sumo_home() / "tools" / "game" / "cross" / "cross.net.xml"
    out = tmp_path / "cross"
    code = main(["run", "--net", str(cross), "--ego-from", "1fi", "--ego-to", "2fo",
                 "--density", "900", "--seed", "3", "--set", "scenario.time_limit=40",
                 "--out", str(out), "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] > 0 and summary["at_fault_collisions"] == 0
    assert "closed-loop score" in capsys.readouterr().out
    # the generated traffic and the resolved route are written down with the run
    assert "1fi" in (out / "config.yaml").read_text()
