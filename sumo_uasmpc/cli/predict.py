"""Predictor commands: ``dataset``, ``train``, ``calibrate`` and ``evaluate`` (``register(subparsers)``).

* ``sumo-uasmpc dataset --suite FILE --seeds 1000-1011 --out DIR`` (or ``--scenarios
  LAYOUT:MANEUVER,... --densities low,high``) simulates every (scenario, density, seed) with the
  suite's own traffic and writes ``DIR/shards/*.npz`` + ``DIR/manifest.json`` (``datasets``;
  resumable). ``--like DIR --splits test --perception-noise X`` rebuilds a split of another
  dataset with another perception noise (same runs, same split).
* ``sumo-uasmpc train CONFIG [--data DIR] [--out FILE]`` trains one predictor from a YAML
  training config (``config.training``) until early stopping and writes its checkpoint.
* ``sumo-uasmpc calibrate --predictors ... --horizon 3|8 --data DIR`` fits per-step covariance
  factors on the validation split and stores them with each checkpoint (constant velocity: its
  calibration file) (``prediction.recalibrate``).
* ``sumo-uasmpc evaluate --predictors constant_velocity,trajectron,haicu --horizon 3|8 --data DIR
  --out DIR [--calibrated] [--all-modes] [--mode-rule RULE]`` writes the Table II analogue
  (``prediction.evaluation``).

Bad input raises ``BadInput`` / ``ConfigError`` / ``ScenarioError`` (exit status 2). Heavy
modules (libsumo, torch) are imported inside the handlers only, through their own packages.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from pathlib import Path
from typing import Optional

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


def _density_list(text: str) -> list:
    """``'low,high,250'`` -> ['low', 'high', 250.0] (level names or veh/h/lane), order kept."""
    from sumo_uasmpc.cli import BadInput

    out: list = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            value: object = float(part)
        except ValueError:
            value = part
        if isinstance(value, float) and not (value > 0):
            raise BadInput(f"--densities: expected level names or positive numbers, got {text!r}")
        if value not in out:
            out.append(value)
    if not out:
        raise BadInput("--densities: empty list")
    return out


# ------------------------------------------------------------------------------------ dataset


def _dataset_sources(args: argparse.Namespace) -> tuple[list, Optional[dict], dict]:
    """(sources, fixed split or None, DatasetConfig overrides from a --like dataset)."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.sources import Source, parse_scenario, sources_from_suite

    given = [bool(args.suite), bool(args.scenarios), bool(args.like)]
    if sum(given) != 1:
        raise BadInput("dataset: give exactly one of --suite FILE, --scenarios LAYOUT:MANEUVER[,...] or --like DIR")
    if args.like:
        from sumo_uasmpc.datasets.store import load_manifest

        try:
            manifest = load_manifest(args.like)
        except (FileNotFoundError, ValueError) as exc:
            raise BadInput(f"--like: {exc}") from None
        keep = set(args.splits.split(",")) if args.splits else {"train", "val", "test"}
        entries = [e for e in manifest["sources"] if e["split"] in keep]
        if not entries:
            raise BadInput(f"--splits: no source of {args.like} is in {sorted(keep)}")
        sources = [Source(e["scenario"], int(e["seed"]), e["density"]) for e in entries]
        return sources, {s.name: e["split"] for s, e in zip(sources, entries)}, manifest["config"]
    seeds = parse_int_list(args.seeds, "--seeds")
    if args.suite:
        try:
            sources = sources_from_suite(args.suite, seeds)
        except ValueError as exc:
            raise BadInput(f"--seeds: {exc}") from None
        return sources, None, {}
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    for n in names:
        try:
            parse_scenario(n)
        except ValueError as exc:
            raise BadInput(f"--scenarios: {exc}") from None
    densities = _density_list(args.densities)
    return [Source(n, s, d) for n in names for d in densities for s in seeds], None, {}


def _check_scenarios(sources) -> None:
    """Generate each distinct (layout, manoeuvre, density) once aside, so that an unknown name
    or level is a ScenarioError (exit 2) before the output folder appears."""
    import tempfile

    from sumo_uasmpc.datasets.recording import scenario_for

    seen = set()
    with tempfile.TemporaryDirectory(prefix="uasmpc-ds-check-") as tmp:
        for src in sources:
            key = (src.scenario, src.density)
            if key not in seen:
                seen.add(key)
                scenario_for(src, Path(tmp) / str(len(seen)))


def _cmd_dataset(args: argparse.Namespace) -> int:
    import dataclasses

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.recording import DatasetConfig, build_dataset

    sources, splits, like_cfg = _dataset_sources(args)
    try:
        if like_cfg:
            base = DatasetConfig.from_dict(like_cfg)
            noise = base.perception_noise if args.perception_noise is None else args.perception_noise
            cfg = dataclasses.replace(base, perception_noise=noise)
        else:
            cfg = DatasetConfig(duration=args.duration, warmup=args.warmup, sample_every=args.sample_every,
                                val_fraction=args.val_fraction, test_fraction=args.test_fraction,
                                perception_noise=0.5 if args.perception_noise is None else args.perception_noise)
    except (ValueError, TypeError) as exc:
        raise BadInput(str(exc)) from None
    _check_scenarios(sources)
    manifest = build_dataset(sources, args.out, cfg, progress=not args.quiet, splits=splits)
    c = manifest["counts"]
    print(f"wrote {args.out}/ ({len(sources)} sources, {manifest['build_seconds_total']:.0f} s of simulation)")
    for split in ("train", "val", "test"):
        print(f"  {split:<5}  short {c[split]['short']:>7}  long {c[split]['long']:>7}  "
              f"{len(manifest['split'][split])} (scenario, seed) groups")
    return 0


# ------------------------------------------------------------------------------------ train


def _cmd_train(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config.training import load_train_config

    cfg = load_train_config(args.config, {"data": args.data, "out": args.out})

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.store import load_manifest, load_split
    from sumo_uasmpc.prediction.cvae import ModelConfig
    from sumo_uasmpc.prediction.features import FeatureConfig
    from sumo_uasmpc.prediction.learned import VARIANTS
    from sumo_uasmpc.prediction.training import TrainConfig, set_threads, train, update_checkpoint

    torch_version = set_threads(cfg.threads)
    try:
        manifest = load_manifest(cfg.data)
        train_data = load_split(cfg.data, "train", cfg.horizon, cfg.max_train_samples, cfg.train.seed)
        val_data = load_split(cfg.data, "val", cfg.horizon, cfg.max_val_samples, cfg.train.seed + 1)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"{args.config}: data: {exc}") from None
    sizes = {sp: sum(e["samples"][cfg.horizon] for e in manifest["sources"] if e["split"] == sp)
             for sp in ("train", "val")}
    sizes = {"train_available": sizes["train"], "val_available": sizes["val"]}
    feature = FeatureConfig(**manifest["config"]["feature"])
    model = ModelConfig.for_data(train_data, VARIANTS[cfg.predictor], **cfg.model.model_dump())
    tcfg = TrainConfig(model=model, feature=feature, **cfg.train.model_dump())
    print(f"training {cfg.predictor} ({cfg.horizon}) on {len(train_data)} samples, validating on {len(val_data)}; "
          f"at most {tcfg.max_iterations} iterations, stopping after {tcfg.patience} validations "
          f"({tcfg.eval_every} iterations apart) without a gain of {tcfg.min_delta} nats")
    result = train(tcfg, train_data, val_data, cfg.out, progress=not args.quiet)
    update_checkpoint(cfg.out, training={
        "predictor": cfg.predictor, "horizon": cfg.horizon, "config_file": str(args.config),
        "data": str(cfg.data), "data_split": manifest["split"], **sizes,
        "train_samples": len(train_data), "val_samples": len(val_data),
        "train_seconds": round(result["train_seconds"], 1), "iterations": result["iterations"],
        "epochs": round(result["epochs"], 2), "best_iteration": result["best_iteration"],
        "stopped_by": result["stopped_by"], "samples_per_second": round(result["samples_per_second"], 1),
        "initial_val_nll": result["initial_val"]["nll"], "history": result["history"],
        "parameters": result["parameters"], "threads": cfg.threads, "torch": torch_version,
    })
    print(f"best val NLL {result['best_val']:.3f} (iteration {result['best_iteration']} of {result['iterations']}, "
          f"stopped by {result['stopped_by']}; initial {result['initial_val']['nll']:.3f}); "
          f"{result['train_seconds']:.0f} s, {result['samples_per_second']:.0f} samples/s; wrote {cfg.out}")
    return 0


# ------------------------------------------------------------------------------------ evaluate


def _predictor_names(text: str) -> list[str]:
    from sumo_uasmpc.cli import BadInput

    names = [n.strip() for n in text.split(",") if n.strip()]
    known = ("constant_velocity", "trajectron", "haicu")
    bad = [n for n in names if n not in known]
    if not names or bad:
        raise BadInput(f"--predictors: unknown {bad or 'empty'}; choose from {', '.join(known)}")
    return names


def _horizon_name(text: str) -> str:
    from sumo_uasmpc.cli import BadInput

    horizon = {"3": "short", "short": "short", "8": "long", "long": "long"}.get(str(text))
    if horizon is None:
        raise BadInput(f"--horizon: must be 3 (short) or 8 (long) seconds, got {text!r}")
    return horizon


def _checkpoint_args(items: list[str]) -> dict[str, Path]:
    from sumo_uasmpc.cli import BadInput

    out = {}
    for item in items:
        name, _, path = item.partition("=")
        if name not in ("trajectron", "haicu") or not path:
            raise BadInput(f"--checkpoint: expected trajectron=PATH or haicu=PATH, got {item!r}")
        out[name] = Path(path)
    return out


def _load_eval_split(args: argparse.Namespace, split: str, horizon: str):
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.store import load_split
    from sumo_uasmpc.prediction.evaluation import complete_futures

    if args.max_samples < 1:
        raise BadInput(f"--max-samples: must be >= 1, got {args.max_samples}")
    try:
        batch = load_split(args.data, split, horizon)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"--data: {exc}") from None
    return complete_futures(batch, args.max_samples, args.seed)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput

    names = _predictor_names(args.predictors)
    horizon = _horizon_name(args.horizon)
    checkpoints = _checkpoint_args(args.checkpoint)
    from sumo_uasmpc.prediction.evaluation import evaluate_predictors, write_report

    batch = _load_eval_split(args, args.split, horizon)
    if any(n != "constant_velocity" for n in names):
        from sumo_uasmpc.prediction.training import set_threads

        set_threads(args.threads)
    try:
        from sumo_uasmpc.prediction.modes import ModeRule

        rules = [ModeRule.parse(text) for text in args.mode_rule]
        results = evaluate_predictors(names, batch, checkpoints, args.ece_samples, args.seed, not args.quiet,
                                      calibrated=args.calibrated, all_modes=args.all_modes,
                                      cv_calibration=args.cv_calibration, mode_rules=rules)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    dur = {"short": "3 s (10 x 0.3 s)", "long": "8 s (10 x 0.8 s)"}[horizon]
    title = f"Prediction metrics, horizon {dur}, {args.split} split of {Path(args.data).name} ({len(batch)} samples)"
    files = write_report(results, args.out, title, {"data": str(args.data), "split": args.split, "horizon": horizon})
    print(files["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in files.values())}")
    return 0


# ------------------------------------------------------------------------------------ calibrate


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput

    names = _predictor_names(args.predictors)
    horizon = _horizon_name(args.horizon)
    checkpoints = _checkpoint_args(args.checkpoint)
    if args.objective not in ("ece", "nll"):
        raise BadInput(f"--objective: must be ece or nll, got {args.objective!r}")
    from sumo_uasmpc.prediction.recalibrate import calibrate_predictor

    batch = _load_eval_split(args, "val", horizon)
    if any(n != "constant_velocity" for n in names):
        from sumo_uasmpc.prediction.training import set_threads

        set_threads(args.threads)
    for name in names:
        try:
            cal, where = calibrate_predictor(name, batch, checkpoints.get(name), args.objective, args.samples,
                                             args.seed, data=str(args.data), cv_file=args.cv_calibration,
                                             progress=not args.quiet)
        except (FileNotFoundError, ValueError) as exc:
            raise BadInput(str(exc)) from None
        m = cal.metrics
        print(f"{name} ({horizon}): factors {' '.join(f'{v:.3g}' for v in cal.scales)}; validation ECE "
              f"{m['ECE_before']:.3f} -> {m['ECE_after']:.3f}, NLL {m['NLL_before']:.3f} -> {m['NLL_after']:.3f} "
              f"({m['count']} samples); wrote {where}")
    return 0


# ------------------------------------------------------------------------------------ parsers


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``dataset``, ``train``, ``calibrate`` and ``evaluate`` commands."""
    ds = subparsers.add_parser("dataset", help="build the predictor dataset from SUMO runs of suite scenarios")
    ds.add_argument("--suite", type=Path, help="suite file (configs/suites/standard.yaml): its (layout, manoeuvre, "
                    "density) entries, each with every --seeds seed")
    ds.add_argument("--scenarios", help="comma list of LAYOUT:MANEUVER (with --densities)")
    ds.add_argument("--like", type=Path, help="a dataset folder: its sources and split again (with --splits and "
                    "--perception-noise: a perception variant, e.g. of the test split)")
    ds.add_argument("--splits", help="with --like: comma list of the splits to rebuild (default all)")
    ds.add_argument("--seeds", default="1000-1009", help="traffic/SUMO/perception seeds, e.g. 1000-1009 "
                    "(never the suite's own scenario seeds)")
    ds.add_argument("--densities", default="low,medium,high", help="with --scenarios: suite levels or veh/h/lane")
    ds.add_argument("--perception-noise", type=float, help="PerceptionModel noise in [0, 1] (default 0.5)")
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
    _eval_arguments(ev)
    ev.add_argument("--split", default="test", choices=("train", "val", "test"))
    ev.add_argument("--out", type=Path, required=True, help="output folder")
    ev.add_argument("--calibrated", action="store_true", help="also rows <predictor>+calibrated (fitted factors)")
    ev.add_argument("--all-modes", action="store_true", help="also rows <predictor>:all_modes (no mode rule)")
    ev.add_argument("--mode-rule", action="append", default=[], metavar="RULE",
                    help="also rows <predictor>[RULE] with another mode rule: 'all' or mass=F,max=N,min=F (repeatable)")
    ev.add_argument("--ece-samples", type=int, default=1000, help="Monte-Carlo draws per step for ECE")
    ev.set_defaults(handler=_cmd_evaluate)

    ca = subparsers.add_parser("calibrate", help="fit per-step covariance factors on the validation split")
    _eval_arguments(ca)
    ca.add_argument("--objective", default="ece", help="ece (default) or nll, minimised per future step")
    ca.add_argument("--samples", type=int, default=200, help="draws per step for the mixture levels of the fit")
    ca.set_defaults(handler=_cmd_calibrate)


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--predictors", default="constant_velocity,trajectron,haicu", help="comma list")
    p.add_argument("--horizon", required=True, help="3 (short, 10 x 0.3 s) or 8 (long, 10 x 0.8 s)")
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="use (calibrate: write into) this checkpoint for trajectron/haicu (default: the committed one)")
    p.add_argument("--cv-calibration", type=Path, help="constant velocity's calibration file (default: the shipped one)")
    p.add_argument("--max-samples", type=int, default=4000, help="random subset of the split (seeded)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
