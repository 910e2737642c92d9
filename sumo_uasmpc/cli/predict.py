"""Predictor commands: ``dataset``, ``train`` and ``evaluate`` (``register(subparsers)``).

* ``sumo-uasmpc dataset (--suite FILE | --scenarios A,B) --seeds 0-4 --densities 160,280 --out DIR``
  simulates every (scenario, seed, density) and writes ``DIR/shards/*.npz`` + ``DIR/manifest.json``
  (``prediction.dataset``; resumable: finished sources are skipped).
* ``sumo-uasmpc train CONFIG [--data DIR] [--out FILE]`` trains one predictor from a YAML
  training config (``prediction.train_config``) and writes its checkpoint.
* ``sumo-uasmpc evaluate --predictors constant_velocity,trajectron,haicu --horizon 3|8 --data DIR
  --out DIR`` writes the Table II analogue (``prediction.evaluation``).

Bad input raises ``BadInput`` / ``ConfigError`` / ``ScenarioError`` (exit status 2). Heavy
modules (libsumo, torch) are imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["parse_int_list", "register"]


def parse_int_list(text: str, what: str) -> list[int]:
    """``'0,2,5-7'`` -> [0, 2, 5, 6, 7]; BadInput naming ``what`` otherwise."""
    from sumo_uasmpc.cli import BadInput

    out: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) and int(m.group(2)) < int(m.group(1))):
            raise BadInput(f"{what}: expected integers like '0,1,3-5', got {text!r}")
        out += list(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    if not out:
        raise BadInput(f"{what}: empty list")
    return sorted(set(out))


def _float_list(text: str, what: str) -> list[float]:
    from sumo_uasmpc.cli import BadInput

    try:
        vals = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise BadInput(f"{what}: expected numbers like '160,280', got {text!r}") from None
    if not vals or any(not (v > 0) for v in vals):
        raise BadInput(f"{what}: expected positive numbers, got {text!r}")
    return sorted(set(vals))


# ------------------------------------------------------------------------------------ dataset


def _cmd_dataset(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.recording import DatasetConfig, Source, build_dataset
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
    seeds = parse_int_list(args.seeds, "--seeds")
    densities = _float_list(args.densities, "--densities")
    try:
        cfg = DatasetConfig(duration=args.duration, warmup=args.warmup, sample_every=args.sample_every,
                            val_fraction=args.val_fraction, test_fraction=args.test_fraction)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    sources = [Source(n, s, d) for n in names for s in seeds for d in densities]
    manifest = build_dataset(sources, args.out, cfg, progress=not args.quiet)
    c = manifest["counts"]
    print(f"wrote {args.out}/ ({len(sources)} sources)")
    for split in ("train", "val", "test"):
        print(f"  {split:<5}  short {c[split]['short']:>7}  long {c[split]['long']:>7}  "
              f"{', '.join(manifest['split'][split])}")
    return 0


# ------------------------------------------------------------------------------------ train


def _cmd_train(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config.training import load_train_config

    cfg = load_train_config(args.config, {"data": args.data, "out": args.out})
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
    result = train(tcfg, train_data, val_data, cfg.out, progress=not args.quiet)
    torch_runtime.annotate_checkpoint(cfg.out, {
        "predictor": cfg.predictor, "horizon": cfg.horizon, "config_file": str(args.config),
        "data": str(cfg.data), "data_split": manifest["split"], **sizes,
        "train_samples": len(train_data), "val_samples": len(val_data),
        "train_seconds": round(result["train_seconds"], 1), "best_epoch": result["best_epoch"],
        "epochs_run": len(result["history"]), "stopped_early": result["stopped_early"],
        "initial_val_nll": result["initial_val"]["nll"], "history": result["history"],
        "threads": cfg.threads, "torch": torch_runtime.version(),
    })
    print(f"best val NLL {result['best_val']:.3f} (epoch {result['best_epoch']}, initial "
          f"{result['initial_val']['nll']:.3f}); {result['train_seconds']:.0f} s; wrote {cfg.out}")
    return 0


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
