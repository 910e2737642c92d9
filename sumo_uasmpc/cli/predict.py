"""Predictor commands: ``dataset``, ``train`` and ``evaluate`` (``register(subparsers)``).

* ``sumo-uasmpc dataset (--suite FILE | --scenarios A,B) --seeds 0-4 --densities 160,280 --out DIR``
  simulates every (scenario, seed, density) and writes ``DIR/shards/*.npz`` + ``DIR/manifest.json``
  (``prediction.dataset``; resumable: finished sources are skipped).
* ``sumo-uasmpc train CONFIG [--data DIR] [--out FILE]`` trains one predictor from a YAML
  training config (``prediction.train_config``) and writes its checkpoint.
* ``sumo-uasmpc evaluate --predictors constant_velocity,trajectron,haicu --horizon 3|8 --data DIR
  --out DIR`` writes the Table II analogue (``prediction.evaluation``).

Bad input raises ``BadInput`` / ``ConfigError`` / ``ScenarioError`` (exit status 2): every
number is finite and bounded (the limits below), and a damaged dataset (manifest, shard) is one
line naming the file. ``train`` builds its checkpoint beside ``out`` and moves it into place
only when training and its annotation are done, so a stopped training never replaces a
checkpoint. Heavy modules (libsumo, torch) are imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
from pathlib import Path
from typing import Optional

log = logging.getLogger(__name__)

__all__ = ["parse_int_list", "register"]

#: (scenario, seed, density) sources of one dataset at most (each is a SUMO run of minutes).
DATASET_SOURCES_MAX = 10_000
#: Samples ``evaluate`` draws from a split at most, and Monte-Carlo draws per step for ECE
#: (memory grows with samples x draws x steps).
EVAL_SAMPLES_MAX = 10_000_000
ECE_SAMPLES_MAX = 100_000
#: torch threads at most (as a training config's ``threads``).
THREADS_MAX = 64


def parse_int_list(text: str, what: str, maximum: Optional[int] = None, max_count: Optional[int] = None) -> list[int]:
    """``'0,2,5-7'`` -> [0, 2, 5, 6, 7]; BadInput naming ``what`` otherwise, also for a value
    above ``maximum`` or more than ``max_count`` values (checked before a range is expanded)."""
    from sumo_uasmpc.cli import BadInput

    ranges: list[tuple[int, int]] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) and int(m.group(2)) < int(m.group(1))):
            raise BadInput(f"{what}: expected integers like '0,1,3-5', got {text!r}")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if maximum is not None and hi > maximum:
            raise BadInput(f"{what}: {hi} is above the largest allowed value {maximum}")
        ranges.append((lo, hi))
    if not ranges:
        raise BadInput(f"{what}: empty list")
    if max_count is not None and sum(hi - lo + 1 for lo, hi in ranges) > max_count:
        raise BadInput(f"{what}: more than {max_count} values")
    return sorted({v for lo, hi in ranges for v in range(lo, hi + 1)})


def _float_list(text: str, what: str, maximum: float) -> list[float]:
    from sumo_uasmpc.cli import BadInput

    try:
        vals = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise BadInput(f"{what}: expected numbers like '160,280', got {text!r}") from None
    if not vals or any(not (math.isfinite(v) and 0 < v <= maximum) for v in vals):
        raise BadInput(f"{what}: expected numbers in (0, {maximum:g}], got {text!r}")
    return sorted(set(vals))


def _check_number(value: Optional[float], option: str, low: float, high: float, low_open: bool = False) -> None:
    """BadInput unless ``value`` (None: not given) is finite and in [low, high] ((low, high]
    with ``low_open``)."""
    from sumo_uasmpc.cli import BadInput

    if value is None:
        return
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        raise BadInput(f"{option}: must be a number in {'(' if low_open else '['}{low:g}, {high:g}] (got {value})")


# ------------------------------------------------------------------------------------ dataset


def _cmd_dataset(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.recording import DatasetConfig, DatasetLocked, Source, build_dataset
    from sumo_uasmpc.scenarios import default_scenario_names, load_suite

    DEFAULT_SCENARIOS = default_scenario_names()

    if bool(args.suite) == bool(args.scenarios):
        raise BadInput("dataset: give exactly one of --suite FILE or --scenarios NAME[,NAME...]")
    if args.suite:
        names = sorted({f"suite:{e.spec.layout}:{e.spec.maneuver}" for e in load_suite(args.suite)})
    else:
        names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
        for n in names:
            if not n.startswith("suite:") and n not in DEFAULT_SCENARIOS:
                raise BadInput(f"--scenarios: unknown scenario {n!r}; use {sorted(DEFAULT_SCENARIOS)} "
                               "or suite:LAYOUT[:MANEUVER]")
    from sumo_uasmpc.config.run import DURATION_MAX, SEED_MAX
    from sumo_uasmpc.scenarios.traffic import MAX_DENSITY

    seeds = parse_int_list(args.seeds, "--seeds", maximum=SEED_MAX, max_count=DATASET_SOURCES_MAX)
    densities = _float_list(args.densities, "--densities", MAX_DENSITY)
    if len(names) * len(seeds) * len(densities) > DATASET_SOURCES_MAX:
        raise BadInput(f"--seeds, --densities: {len(names) * len(seeds) * len(densities)} sources, "
                       f"at most {DATASET_SOURCES_MAX}")
    _check_number(args.duration, "--duration", 0, DURATION_MAX, low_open=True)
    _check_number(args.warmup, "--warmup", 0, DURATION_MAX)
    _check_number(args.sample_every, "--sample-every", 0, DURATION_MAX, low_open=True)
    for value, option in ((args.val_fraction, "--val-fraction"), (args.test_fraction, "--test-fraction")):
        if not (math.isfinite(value) and 0 <= value < 1):
            raise BadInput(f"{option}: must be a number in [0, 1) (got {value})")
    try:
        cfg = DatasetConfig(duration=args.duration, warmup=args.warmup, sample_every=args.sample_every,
                            val_fraction=args.val_fraction, test_fraction=args.test_fraction)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    sources = [Source(n, s, d) for n in names for s in seeds for d in densities]
    try:
        manifest = build_dataset(sources, args.out, cfg, progress=not args.quiet)
    except DatasetLocked as exc:
        raise BadInput(str(exc)) from None
    c = manifest["counts"]
    print(f"wrote {args.out}/ ({len(sources)} sources)")
    for split in ("train", "val", "test"):
        print(f"  {split:<5}  short {c[split]['short']:>7}  long {c[split]['long']:>7}  "
              f"{', '.join(manifest['split'][split])}")
    return 0


# ------------------------------------------------------------------------------------ train


def _cmd_train(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config.training import load_train_config
    from sumo_uasmpc.files import check_output_file

    cfg = load_train_config(args.config, {"data": args.data, "out": args.out})
    if args.out is None:  # --out was checked before the command started; the config's out now
        check_output_file(cfg.out, f"out of {args.config}")
    import numpy as np

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.prediction.cvae import ModelConfig
    from sumo_uasmpc.datasets.recording import load_manifest, load_split
    from sumo_uasmpc.prediction.features import FeatureConfig
    from sumo_uasmpc.prediction import torch_runtime
    from sumo_uasmpc.prediction.training import TrainConfig, train

    torch_runtime.set_threads(cfg.threads)
    try:
        manifest = load_manifest(cfg.data)
        train_data = load_split(cfg.data, "train", cfg.horizon)
        val_data = load_split(cfg.data, "val", cfg.horizon)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"{args.config}: data: {exc}") from None
    rng = np.random.default_rng(cfg.train.seed)
    sizes = {"train_available": len(train_data), "val_available": len(val_data)}
    for limit, name in ((cfg.max_train_samples, "train"), (cfg.max_val_samples, "val")):
        data = train_data if name == "train" else val_data
        if limit is not None and len(data) > limit:
            data = data.select(np.sort(rng.choice(len(data), limit, replace=False)))
        if name == "train":
            train_data = data
        else:
            val_data = data
    feature = FeatureConfig(**manifest["config"]["feature"])
    model = ModelConfig.for_data(train_data, cfg.predictor == "haicu", **cfg.model.model_dump())
    tcfg = TrainConfig(model=model, feature=feature, **cfg.train.model_dump())
    print(f"training {cfg.predictor} ({cfg.horizon}) on {len(train_data)} samples, "
          f"validating on {len(val_data)}; budget {tcfg.max_seconds:.0f} s")
    staging = _staging_checkpoint(cfg.out)
    try:
        result = train(tcfg, train_data, val_data, staging, progress=not args.quiet)
        _annotate(staging, cfg, args, manifest, sizes, train_data, val_data, result)
        os.replace(staging, cfg.out)  # the finished checkpoint, whole, or the old one untouched
    finally:
        for left in (staging, staging.with_name(staging.name + ".tmp")):
            left.unlink(missing_ok=True)
    print(f"best val NLL {result['best_val']:.3f} (epoch {result['best_epoch']}, initial "
          f"{result['initial_val']['nll']:.3f}); {result['train_seconds']:.0f} s; wrote {cfg.out}")
    return 0


def _staging_checkpoint(out: Path) -> Path:
    """Where ``train`` writes: ``.<name>.part-<pid>`` beside ``out`` (its folder created);
    staging files of trainings whose process is gone are removed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for left in out.parent.glob(f".{out.name}.part-*"):
        pid = left.name.rsplit("-", 1)[-1].split(".")[0]
        if pid.isdigit() and not _alive(int(pid)):
            left.unlink(missing_ok=True)
    return out.with_name(f".{out.name}.part-{os.getpid()}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _annotate(path: Path, cfg, args, manifest: dict, sizes: dict, train_data, val_data, result: dict) -> None:
    """The checkpoint's ``training`` record: what it was trained on, how, and how it went."""
    from sumo_uasmpc.prediction import torch_runtime

    torch_runtime.annotate_checkpoint(path, {
        "predictor": cfg.predictor, "horizon": cfg.horizon, "config_file": str(args.config),
        "data": str(cfg.data), "data_split": manifest["split"], **sizes,
        "train_samples": len(train_data), "val_samples": len(val_data),
        "train_seconds": round(result["train_seconds"], 1), "best_epoch": result["best_epoch"],
        "epochs_run": len(result["history"]), "stopped_early": result["stopped_early"],
        "initial_val_nll": result["initial_val"]["nll"], "history": result["history"],
        "threads": cfg.threads, "torch": torch_runtime.version(),
    })


# ------------------------------------------------------------------------------------ evaluate


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput

    names = [n.strip() for n in args.predictors.split(",") if n.strip()]
    known = ("constant_velocity", "trajectron", "haicu")
    bad = [n for n in names if n not in known]
    if not names or bad:
        raise BadInput(f"--predictors: unknown {bad or 'empty'}; choose from {', '.join(known)}")
    horizon = {"3": "short", "short": "short", "8": "long", "long": "long"}.get(str(args.horizon))
    if horizon is None:
        raise BadInput(f"--horizon: must be 3 (short) or 8 (long) seconds, got {args.horizon!r}")
    checkpoints = {}
    for item in args.checkpoint:
        name, _, path = item.partition("=")
        if name not in ("trajectron", "haicu") or not path:
            raise BadInput(f"--checkpoint: expected trajectron=PATH or haicu=PATH, got {item!r}")
        checkpoints[name] = Path(path)
    from sumo_uasmpc.config.run import SEED_MAX

    for value, option, high in ((args.max_samples, "--max-samples", EVAL_SAMPLES_MAX),
                                (args.ece_samples, "--ece-samples", ECE_SAMPLES_MAX),
                                (args.threads, "--threads", THREADS_MAX)):
        if not 1 <= value <= high:
            raise BadInput(f"{option}: must be an integer in [1, {high}] (got {value})")
    if not 0 <= args.seed <= SEED_MAX:
        raise BadInput(f"--seed: must be an integer in [0, {SEED_MAX}] (got {args.seed})")

    from sumo_uasmpc.datasets.recording import load_split
    from sumo_uasmpc.prediction.evaluation import complete_futures, evaluate_predictors, write_report

    try:
        batch = load_split(args.data, args.split, horizon)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"--data: {exc}") from None
    batch = complete_futures(batch, args.max_samples, args.seed)
    if any(n != "constant_velocity" for n in names):
        from sumo_uasmpc.prediction import torch_runtime

        torch_runtime.set_threads(args.threads)
    try:
        results = evaluate_predictors(names, batch, checkpoints, args.ece_samples, args.seed, not args.quiet)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    dur = {"short": "3 s (10 x 0.3 s)", "long": "8 s (10 x 0.8 s)"}[horizon]
    title = f"Prediction metrics, horizon {dur}, {args.split} split of {Path(args.data).name} ({len(batch)} samples)"
    files = write_report(results, args.out, title)
    print(files["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in files.values())}")
    return 0


# ------------------------------------------------------------------------------------ parsers


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``dataset``, ``train`` and ``evaluate`` commands."""
    ds = subparsers.add_parser("dataset", help="build the predictor dataset from SUMO runs")
    ds.add_argument("--suite", type=Path, help="suite file (configs/suites/*.yaml): its layouts and manoeuvres")
    ds.add_argument("--scenarios", help="comma list: default scenario names or suite:LAYOUT[:MANEUVER]")
    ds.add_argument("--seeds", default="0-4", help="traffic/SUMO/perception seeds, e.g. 0-4 or 0,3 (default 0-4)")
    ds.add_argument("--densities", default="160,280", help="[veh/h/lane] comma list (default 160,280)")
    ds.add_argument("--out", type=Path, required=True, help="dataset folder (resumed if it exists)")
    ds.add_argument("--duration", type=float, help="[s] simulated time per run (default: the scenario's window)")
    ds.add_argument("--warmup", type=float, default=10.0, help="[s] no samples before this time")
    ds.add_argument("--sample-every", type=float, default=1.0, help="[s] one sample per agent this often")
    ds.add_argument("--val-fraction", type=float, default=0.2, help="share of (scenario, seed) groups")
    ds.add_argument("--test-fraction", type=float, default=0.2, help="share of (scenario, seed) groups")
    ds.add_argument("--quiet", action="store_true", help="no progress bar")
    ds.set_defaults(handler=_cmd_dataset)

    tr = subparsers.add_parser("train", help="train a learned predictor from a YAML training config")
    tr.add_argument("config", type=Path, help="training config, e.g. configs/train/haicu_short.yaml")
    tr.add_argument("--data", type=Path, help="dataset folder (overrides the config's data)")
    tr.add_argument("--out", type=Path, help="checkpoint file (overrides the config's out)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(handler=_cmd_train)

    ev = subparsers.add_parser("evaluate", help="prediction metrics table (Table II analogue)")
    ev.add_argument("--predictors", default="constant_velocity,trajectron,haicu", help="comma list")
    ev.add_argument("--horizon", required=True, help="3 (short, 10 x 0.3 s) or 8 (long, 10 x 0.8 s)")
    ev.add_argument("--data", type=Path, required=True, help="dataset folder")
    ev.add_argument("--split", default="test", choices=("train", "val", "test"))
    ev.add_argument("--out", type=Path, required=True, help="output folder")
    ev.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="use this checkpoint for trajectron/haicu (default: the committed one)")
    ev.add_argument("--max-samples", type=int, default=4000, help="random subset of the split (seeded)")
    ev.add_argument("--ece-samples", type=int, default=1000, help="Monte-Carlo draws per step for ECE")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--threads", type=int, default=1, help="torch threads")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(handler=_cmd_evaluate)
