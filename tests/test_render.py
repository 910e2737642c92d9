"""Render: top-down figures and GIFs of a recorded run; the keep-out polygon matches the planner's
closed-form keep-out margin."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from sumo_uasmpc.cli import EXIT_BAD_INPUT, main
from sumo_uasmpc.planning.collision import chi2_radius, keepout_margin
from sumo_uasmpc.experiments.render import keepout_polygon

ROOT = Path(__file__).resolve().parent.parent


def test_keepout_polygon_is_the_closed_form_keepout_boundary():
    mean = np.array([3.0, -1.0])
    cov = np.array([[0.8, 0.3], [0.3, 0.4]])
    half, p = (3.2, 1.4), 0.9
    radius = chi2_radius(p)
    poly = keepout_polygon(mean, cov, radius, half, angle=0.0, n=400)
    margins = np.array([keepout_margin(x, mean, cov, half, p) for x in poly])
    assert np.all(np.abs(margins) < 2e-3 * radius), margins.min()
    outward = mean + 1.05 * (poly - mean)
    inward = mean + 0.9 * (poly - mean)
    assert all(keepout_margin(x, mean, cov, half, p) > 0 for x in outward)
    assert all(keepout_margin(x, mean, cov, half, p) < 0 for x in inward)
    # the rectangle turns with the ego: at 90 degrees the long side is along y
    turned = keepout_polygon(mean, np.eye(2) * 1e-8, radius, (3.0, 1.0), angle=np.pi / 2)
    extent = turned.max(axis=0) - turned.min(axis=0)
    assert extent[1] == pytest.approx(6.0, abs=0.01) and extent[0] == pytest.approx(2.0, abs=0.01)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A short recorded episode with forecasts and plans (agents are near by 36 s)."""
    base = tmp_path_factory.mktemp("render")
    mp = pytest.MonkeyPatch()
    mp.setenv("SUMO_UASMPC_CACHE", str(base / "cache"))
    out = base / "run"
    code = main(["run", str(ROOT / "configs" / "default.yaml"), "--set", "scenario.time_limit=9",
                 "--out", str(out), "--quiet"])
    mp.undo()
    assert code == 0
    return out


def _png_ok(path: Path) -> None:
    from PIL import Image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    assert img.shape[0] > 400 and img.std() > 10  # not a blank canvas


@pytest.mark.sumo
def test_render_writes_an_image_for_a_recorded_run(recorded_run, capsys):
    assert main(["render", str(recorded_run), "--step", "-1"]) == 0
    written = sorted((recorded_run / "render").glob("step_*.png"))
    assert len(written) == 1 and str(written[0]) in capsys.readouterr().out
    _png_ok(written[0])
    # the drawn step has agents with forecasts and a plan
    import pandas as pd

    steps = pd.read_parquet(recorded_run / "steps.parquet")
    t = steps["t"].iloc[-2]
    preds = pd.read_parquet(recorded_run / "predictions.parquet")
    assert np.isclose(preds["t"], t).any()
    out = recorded_run / "explicit.png"
    assert main(["render", str(recorded_run), "--step", str(len(steps) - 2), "--out", str(out)]) == 0
    _png_ok(out)


@pytest.mark.sumo
def test_render_without_forecasts_and_animate(recorded_run, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(recorded_run, bare)
    (bare / "predictions.parquet").unlink()
    (bare / "plans.parquet").unlink()
    assert main(["render", str(bare)]) == 0
    _png_ok(next((bare / "render").glob("step_*.png")))
    gif = tmp_path / "episode.gif"
    assert main(["render", str(recorded_run), "--animate", "--stride", "20", "--out", str(gif)]) == 0
    from PIL import Image

    assert Image.open(gif).n_frames > 2
    assert not list(tmp_path.glob(".*partial*"))


@pytest.mark.sumo
def test_render_bad_input_exits_2(recorded_run, tmp_path, capsys):
    assert main(["render", str(tmp_path)]) == EXIT_BAD_INPUT
    assert "steps.parquet" in capsys.readouterr().err
    assert main(["render", str(recorded_run), "--step", "100000"]) == EXIT_BAD_INPUT
    assert "--step" in capsys.readouterr().err
    assert main(["render", str(recorded_run), "--animate", "--out", str(tmp_path / "x.mp4")]) == EXIT_BAD_INPUT
    assert not (tmp_path / "x.mp4").exists()
