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

Bad input raises ``BadInput`` / ``ConfigError`` / ``ScenarioError`` (exit status 2): every
number is finite and bounded (the limits below), a scenario name, density level or split name
is checked before anything is simulated, and a damaged dataset (manifest, shard) is one line
naming the file. ``dataset`` builds under a lock (one build per folder). ``train`` builds its
checkpoint beside ``out`` and moves it into place only when training and its annotation are
done, so a stopped training never replaces a checkpoint; ``calibrate`` checks the files it
writes before it fits. Heavy modules (libsumo, torch) are imported inside the handlers only,
through their own packages (torch through ``prediction.torch_runtime``).
"""

from __future__ import annotations

import argparse
import json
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
#: Samples ``evaluate`` and ``calibrate`` draw from a split at most, and Monte-Carlo draws per
#: step for ECE and for the calibration fit (memory grows with samples x draws x steps).
EVAL_SAMPLES_MAX = 10_000_000
ECE_SAMPLES_MAX = 100_000
#: torch threads at most (as a training config's ``threads``).
THREADS_MAX = 64

PREDICTOR_NAMES: tuple[str, ...] = ("constant_velocity", "trajectron", "haicu")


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


def _density_list(text: str) -> list:
    """``'low,high,250'`` -> ['low', 'high', 250.0] (level names or veh/h/lane), order kept.
    BadInput naming ``--densities`` for an unknown level name or a number that is not finite
    and in (0, MAX_DENSITY] (which levels a layout offers is checked per scenario)."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.scenarios.traffic import DENSITY_LEVELS, MAX_DENSITY

    levels = sorted({lvl for family in DENSITY_LEVELS.values() for lvl in family})
    out: list = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            value: object = float(part)
        except ValueError:
            value = part
        if isinstance(value, float) and not (math.isfinite(value) and 0 < value <= MAX_DENSITY):
            raise BadInput(f"--densities: expected level names {levels} or numbers in (0, {MAX_DENSITY:g}] "
                           f"veh/h/lane, got {part!r}")
        if isinstance(value, str) and value not in levels:
            raise BadInput(f"--densities: unknown level {value!r}; choose from {levels} or give veh/h/lane")
        if value not in out:
            out.append(value)
    if not out:
        raise BadInput("--densities: empty list")
    return out


def _check_number(value: Optional[float], option: str, low: float, high: float, low_open: bool = False) -> None:
    """BadInput unless ``value`` (None: not given) is finite and in [low, high] ((low, high]
    with ``low_open``)."""
    from sumo_uasmpc.cli import BadInput

    if value is None:
        return
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        raise BadInput(f"{option}: must be a number in {'(' if low_open else '['}{low:g}, {high:g}] (got {value})")


def _check_int(value: int, option: str, low: int, high: int) -> None:
    from sumo_uasmpc.cli import BadInput

    if not low <= value <= high:
        raise BadInput(f"{option}: must be an integer in [{low}, {high}] (got {value})")


# ------------------------------------------------------------------------------------ dataset


def _check_sources_count(count: int, options: str) -> None:
    from sumo_uasmpc.cli import BadInput

    if count > DATASET_SOURCES_MAX:
        raise BadInput(f"{options}: {count} sources, at most {DATASET_SOURCES_MAX}")


def _scenario_names(text: str) -> list[str]:
    """The ``--scenarios`` list; BadInput for a name that is not ``LAYOUT:MANEUVER``."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.sources import parse_scenario

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise BadInput("--scenarios: empty list")
    for n in names:
        try:
            parse_scenario(n)
        except ValueError:
            raise BadInput(f"--scenarios: unknown scenario {n!r}: expected LAYOUT:MANEUVER, e.g. "
                           f"four_way_priority:left{_default_hint(n)}") from None
    return names


def _default_hint(name: str) -> str:
    """For a default scenario's name: which LAYOUT:MANEUVER it is."""
    from sumo_uasmpc.scenarios import DEFAULTS_SUITE, load_suite

    for e in load_suite(DEFAULTS_SUITE):
        if e.name == name:
            return f" (the default scenario {name} is {e.spec.layout}:{e.spec.maneuver})"
    return ""


def _check_scenarios(sources) -> None:
    """Each distinct (layout, manoeuvre, density) is one the scenario generator offers (the
    layout exists, offers the manoeuvre, has the density level): BadInput naming the option,
    before anything is simulated or written (nothing is generated here)."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.config.scenario_files import check_scenario_fields
    from sumo_uasmpc.scenarios import ScenarioError

    seen = set()
    for src in sources:
        key = (src.scenario, src.density)
        if key in seen:
            continue
        seen.add(key)
        try:
            check_scenario_fields({"layout": src.layout, "maneuver": src.maneuver, "density": src.density,
                                   "seed": src.seed}, "<dataset>")
        except ScenarioError as exc:
            option = "--densities" if exc.field == "density" else "--scenarios"
            raise BadInput(f"{option}: scenario {src.scenario!r} at density {src.density!r}: "
                           f"{exc.field}: {exc.message}") from None


def _dataset_sources(args: argparse.Namespace) -> tuple[list, Optional[dict], dict]:
    """(sources, fixed split or None, DatasetConfig of a --like dataset or {})."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.config.run import SEED_MAX
    from sumo_uasmpc.datasets.sources import SPLITS, Source, assign_splits, sources_from_suite

    given = [bool(args.suite), bool(args.scenarios), bool(args.like)]
    if sum(given) != 1:
        raise BadInput("dataset: give exactly one of --suite FILE, --scenarios LAYOUT:MANEUVER[,...] or --like DIR")
    keep = {s.strip() for s in args.splits.split(",") if s.strip()} if args.splits else set(SPLITS)
    if not keep or not keep <= set(SPLITS):
        raise BadInput(f"--splits: expected a comma list of {', '.join(SPLITS)}, got {args.splits!r}")
    if args.like:
        from sumo_uasmpc.datasets.store import MANIFEST_NAME, load_manifest

        try:
            manifest = load_manifest(args.like)
        except (FileNotFoundError, ValueError) as exc:
            raise BadInput(f"--like: {exc}") from None
        entries = [e for e in manifest["sources"] if e["split"] in keep]
        if not entries:
            raise BadInput(f"--splits: no source of {args.like} is in {sorted(keep)}")
        _check_sources_count(len(entries), "--like")
        try:
            sources = [Source(e["scenario"], e["seed"], e["density"]) for e in entries]
        except (KeyError, TypeError, ValueError) as exc:
            raise BadInput(f"--like: {Path(args.like) / MANIFEST_NAME}: not a source list of "
                           f"`sumo-uasmpc dataset` ({exc})") from None
        return sources, {s.name: e["split"] for s, e in zip(sources, entries)}, manifest["config"]
    seeds = parse_int_list(args.seeds, "--seeds", maximum=SEED_MAX, max_count=DATASET_SOURCES_MAX)
    if args.suite:
        try:
            sources = sources_from_suite(args.suite, seeds)
        except ValueError as exc:
            if hasattr(exc, "field"):  # a ScenarioError naming the suite file and field
                raise
            raise BadInput(f"--seeds: {exc}") from None
        _check_sources_count(len(sources), "--suite, --seeds")
    else:
        names = _scenario_names(args.scenarios)
        densities = _density_list(args.densities)
        _check_sources_count(len(names) * len(seeds) * len(densities), "--seeds, --densities")
        sources = [Source(n, s, d) for n in names for d in densities for s in seeds]
    if keep == set(SPLITS):
        return sources, None, {}
    # Some splits only: the split of the whole source list, so a test split built alone holds
    # exactly the sources a full build would put in test.
    split_of = assign_splits(sources, args.val_fraction, args.test_fraction)
    sources = [s for s in sources if split_of[s.name] in keep]
    if not sources:
        raise BadInput(f"--splits: no source is in {sorted(keep)} (too few seeds per scenario?)")
    return sources, {s.name: split_of[s.name] for s in sources}, {}


def _cmd_dataset(args: argparse.Namespace) -> int:
    import dataclasses

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.config.run import DURATION_MAX
    from sumo_uasmpc.datasets.recording import DatasetConfig, DatasetLocked, DatasetMismatch, build_dataset

    sources, splits, like_cfg = _dataset_sources(args)
    _check_number(args.perception_noise, "--perception-noise", 0, 1)
    _check_number(args.duration, "--duration", 0, DURATION_MAX, low_open=True)
    _check_number(args.warmup, "--warmup", 0, DURATION_MAX)
    _check_number(args.sample_every, "--sample-every", 0, DURATION_MAX, low_open=True)
    for value, option in ((args.val_fraction, "--val-fraction"), (args.test_fraction, "--test-fraction")):
        if not (math.isfinite(value) and 0 <= value < 1):
            raise BadInput(f"{option}: must be a number in [0, 1) (got {value})")
    if like_cfg:
        if args.like.resolve() == args.out.resolve():
            raise BadInput(f"{args.out}: --out: is the --like dataset itself; give a new folder for the variant")
        try:
            base = DatasetConfig.from_dict(like_cfg)
        except (ValueError, TypeError) as exc:
            raise BadInput(f"--like: {args.like}: its dataset settings are not valid ({exc})") from None
        noise = base.perception_noise if args.perception_noise is None else args.perception_noise
        cfg = dataclasses.replace(base, perception_noise=noise)
    else:
        try:
            cfg = DatasetConfig(duration=args.duration, warmup=args.warmup, sample_every=args.sample_every,
                                val_fraction=args.val_fraction, test_fraction=args.test_fraction,
                                perception_noise=0.5 if args.perception_noise is None else args.perception_noise)
        except (ValueError, TypeError) as exc:
            raise BadInput(str(exc)) from None
    _check_scenarios(sources)
    try:
        manifest = build_dataset(sources, args.out, cfg, progress=not args.quiet, splits=splits)
    except (DatasetLocked, DatasetMismatch) as exc:
        raise BadInput(str(exc)) from None
    c = manifest["counts"]
    print(f"wrote {args.out}/ ({len(sources)} sources, {manifest['build_seconds_total']:.0f} s of simulation)")
    for split in ("train", "val", "test"):
        print(f"  {split:<5}  short {c[split]['short']:>7}  long {c[split]['long']:>7}  "
              f"{len(manifest['split'][split])} (scenario, seed) groups")
    return 0


# ------------------------------------------------------------------------------------ train


def _cmd_train(args: argparse.Namespace) -> int:
    from sumo_uasmpc.config.training import load_train_config
    from sumo_uasmpc.files import check_output_file

    cfg = load_train_config(args.config, {"data": args.data, "out": args.out, "train.seed": args.seed})
    if args.out is None:  # --out was checked before the command started; the config's out now
        check_output_file(cfg.out, f"out of {args.config}")

    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.store import MANIFEST_NAME, load_manifest, load_split
    from sumo_uasmpc.prediction import torch_runtime
    from sumo_uasmpc.prediction.cvae import ModelConfig
    from sumo_uasmpc.prediction.features import FeatureConfig
    from sumo_uasmpc.prediction.learned import VARIANTS
    from sumo_uasmpc.prediction.training import TrainConfig, train

    torch_runtime.set_threads(cfg.threads)
    try:
        manifest = load_manifest(cfg.data)
        train_data = load_split(cfg.data, "train", cfg.horizon, cfg.max_train_samples, cfg.train.seed)
        val_data = load_split(cfg.data, "val", cfg.horizon, cfg.max_val_samples, cfg.train.seed + 1)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"{args.config}: data: {exc}") from None
    sizes = {f"{sp}_available": sum(e["samples"].get(cfg.horizon, 0) for e in manifest["sources"] if e["split"] == sp)
             for sp in ("train", "val")}
    try:
        feature = FeatureConfig(**manifest["config"]["feature"])
        model = ModelConfig.for_data(train_data, VARIANTS[cfg.predictor], **cfg.model.model_dump())
    except (TypeError, ValueError) as exc:
        raise BadInput(f"{args.config}: data: {Path(cfg.data) / MANIFEST_NAME}: does not fit this code's "
                       f"features and model ({exc})") from None
    tcfg = TrainConfig(model=model, feature=feature, **cfg.train.model_dump())
    if tcfg.init:  # fail before training, naming the field
        from sumo_uasmpc.prediction.training import initial_weights

        try:
            initial_weights(Path(tcfg.init), model)
        except (FileNotFoundError, ValueError) as exc:
            raise BadInput(f"{args.config}: train.init: {exc}") from None
    print(f"training {cfg.predictor} ({cfg.horizon}) on {len(train_data)} samples, validating on {len(val_data)}; "
          f"at most {tcfg.max_iterations} iterations, stopping after {tcfg.patience} validations "
          f"({tcfg.eval_every} iterations apart) without a gain of {tcfg.min_delta} nats")
    staging = _staging_checkpoint(cfg.out)
    try:
        result = train(tcfg, train_data, val_data, staging, progress=not args.quiet)
        _annotate(staging, cfg, args, manifest, sizes, train_data, val_data, result)
        os.replace(staging, cfg.out)  # the finished checkpoint, whole, or the old one untouched
    finally:
        staging.unlink(missing_ok=True)
    print(f"best val NLL {result['best_val']:.3f} (iteration {result['best_iteration']} of {result['iterations']}, "
          f"stopped by {result['stopped_by']}; initial {result['initial_val']['nll']:.3f}); "
          f"{result['train_seconds']:.0f} s, {result['samples_per_second']:.0f} samples/s; wrote {cfg.out}")
    return 0


def _staging_checkpoint(out: Path) -> Path:
    """Where ``train`` writes: ``.<name>.part-<pid>`` beside ``out`` (its folder created);
    staging files of trainings whose process is gone are removed, with the temporary files
    of their atomic writes (``..<name>.part-<pid>.*.tmp``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for pattern in (f".{out.name}.part-*", f"..{out.name}.part-*"):
        for left in out.parent.glob(pattern):
            pid = left.name.rsplit(".part-", 1)[-1].split(".")[0]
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
    from sumo_uasmpc.prediction.training import read_checkpoint_data

    # a fine-tuning keeps the record of the training it started from (its init file is replaced)
    earlier = {"init": cfg.train.init, "init_training": read_checkpoint_data(Path(cfg.train.init)).get("training")} \
        if cfg.train.init else {}
    torch_runtime.annotate_checkpoint(path, {
        "predictor": cfg.predictor, "horizon": cfg.horizon, "config_file": str(args.config),
        "data": str(cfg.data), "data_split": manifest["split"], **sizes,
        "train_samples": len(train_data), "val_samples": len(val_data),
        "train_seconds": round(result["train_seconds"], 1), "iterations": result["iterations"],
        "epochs": round(result["epochs"], 2), "best_iteration": result["best_iteration"],
        "stopped_by": result["stopped_by"], "samples_per_second": round(result["samples_per_second"], 1),
        "initial_val_nll": result["initial_val"]["nll"], "history": result["history"],
        "parameters": result["parameters"], "threads": cfg.threads, "torch": torch_runtime.version(), **earlier,
    })


# ------------------------------------------------------------------------------------ evaluate


def _predictor_names(text: str) -> list[str]:
    from sumo_uasmpc.cli import BadInput

    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in PREDICTOR_NAMES]
    if not names or bad:
        raise BadInput(f"--predictors: unknown {bad or 'empty'}; choose from {', '.join(PREDICTOR_NAMES)}")
    return list(dict.fromkeys(names))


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


def _check_eval_numbers(args: argparse.Namespace, draws: tuple[tuple[int, str], ...]) -> None:
    """The numbers ``evaluate`` and ``calibrate`` share, and their Monte-Carlo ``draws``
    ((value, option), ...), finite and bounded."""
    from sumo_uasmpc.config.run import SEED_MAX

    _check_int(args.max_samples, "--max-samples", 1, EVAL_SAMPLES_MAX)
    for value, option in draws:
        _check_int(value, option, 1, ECE_SAMPLES_MAX)
    _check_int(args.threads, "--threads", 1, THREADS_MAX)
    _check_int(args.seed, "--seed", 0, SEED_MAX)


def _load_eval_split(args: argparse.Namespace, split: str, horizon: str):
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.datasets.store import load_split
    from sumo_uasmpc.prediction.evaluation import complete_futures

    try:
        batch = load_split(args.data, split, horizon)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(f"--data: {exc}") from None
    return complete_futures(batch, args.max_samples, args.seed)


def _torch_threads(names: list[str], threads: int) -> None:
    if any(n != "constant_velocity" for n in names):
        from sumo_uasmpc.prediction import torch_runtime

        torch_runtime.set_threads(threads)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput

    names = _predictor_names(args.predictors)
    horizon = _horizon_name(args.horizon)
    checkpoints = _checkpoint_args(args.checkpoint)
    _check_eval_numbers(args, ((args.ece_samples, "--ece-samples"),))
    from sumo_uasmpc.prediction.modes import ModeRule

    rules = []
    for text in args.mode_rule:
        try:
            rules.append(ModeRule.parse(text))
        except ValueError as exc:
            raise BadInput(f"--mode-rule: {exc}") from None
    alphas = _alpha_list(args.alphas) if args.alphas else []
    if args.ece_alpha is not None:
        if not alphas:
            raise BadInput("--ece-alpha: needs --alphas (the covariance scales to evaluate)")
        _read_ece_alpha(args.ece_alpha)  # readable and writable before hours of evaluation
    from sumo_uasmpc.prediction.evaluation import evaluate_predictors, write_report

    batch = _load_eval_split(args, args.split, horizon)
    _torch_threads(names, args.threads)
    try:
        results = evaluate_predictors(names, batch, checkpoints, args.ece_samples, args.seed, not args.quiet,
                                      calibrated=args.calibrated, all_modes=args.all_modes,
                                      cv_calibration=args.cv_calibration, mode_rules=rules, alphas=alphas)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    dur = {"short": "3 s (10 x 0.3 s)", "long": "8 s (10 x 0.8 s)"}[horizon]
    title = f"Prediction metrics, horizon {dur}, {args.split} split of {Path(args.data).name} ({len(batch)} samples)"
    files = write_report(results, args.out, title, {"data": str(args.data), "split": args.split, "horizon": horizon})
    print(files["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in files.values())}")
    if alphas:
        curves = {n: {f"{a:.12g}": results[n]["ECE_by_alpha"][a] for a in alphas} for n in names}
        for n, curve in curves.items():
            best = min(curve, key=curve.get)
            print(f"ECE by alpha, {n}: " + ", ".join(f"{a} {v:.3f}" for a, v in curve.items()) + f" (lowest at {best})")
        if args.ece_alpha is not None:
            from sumo_uasmpc.files import write_text

            latest = _read_ece_alpha(args.ece_alpha)  # again: another horizon may have written it since
            latest.setdefault(horizon, {}).update(curves)
            write_text(args.ece_alpha, json.dumps(latest, indent=1, sort_keys=True) + "\n")
            print(f"wrote {args.ece_alpha} ({horizon})")
    return 0


def _alpha_list(text: str) -> list[float]:
    """``--alphas 0.25,1,4`` -> [0.25, 1.0, 4.0] (sorted, unique), each a valid planner alpha."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.config.run import ALPHA_MAX, ALPHA_MIN

    try:
        vals = sorted({float(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise BadInput(f"--alphas: expected numbers like '0.25,1,4', got {text!r}") from None
    if not vals or any(not (math.isfinite(v) and ALPHA_MIN <= v <= ALPHA_MAX) for v in vals):
        raise BadInput(f"--alphas: expected numbers in [{ALPHA_MIN:g}, {ALPHA_MAX:g}], got {text!r}")
    if len(vals) > 64:
        raise BadInput(f"--alphas: at most 64 values (got {len(vals)})")
    return vals


def _read_ece_alpha(path: Path) -> dict:
    """The ECE-by-alpha record to update ({horizon: {predictor: {alpha: ece}}}); {} if absent.
    Checked writable before any evaluation starts."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.files import check_output_file

    check_output_file(path, "--ece-alpha")
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BadInput(f"{path}: --ece-alpha: not a readable JSON file ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise BadInput(f"{path}: --ece-alpha: expected {{horizon: {{predictor: {{alpha: ece}}}}}}")
    return data


# ------------------------------------------------------------------------------------ calibrate


def _calibration_targets(names: list[str], horizon: str, checkpoints: dict[str, Path],
                         cv_file: Optional[Path]) -> None:
    """The files ``calibrate`` will rewrite (each learned predictor's checkpoint, constant
    velocity's calibration file) can be written: checked before any fit (OutputPathError)."""
    from sumo_uasmpc.cli import BadInput
    from sumo_uasmpc.files import check_output_file
    from sumo_uasmpc.prediction.constant_velocity import CALIBRATION_FILE
    from sumo_uasmpc.prediction.learned import default_checkpoint
    from sumo_uasmpc.types import Horizon

    for name in names:
        if name == "constant_velocity":
            check_output_file(cv_file or CALIBRATION_FILE, "--cv-calibration")
            continue
        path = checkpoints.get(name) or default_checkpoint(name, Horizon.named(horizon))
        if not Path(path).is_file():
            raise BadInput(f"{path}: --checkpoint: checkpoint file not found")
        check_output_file(path, "--checkpoint")


def _speed_bins(text: Optional[str]) -> tuple[float, ...]:
    """``--speed-bins`` '0.5,5' -> (0.5, 5.0): strictly increasing positive speeds [m/s]."""
    from sumo_uasmpc.cli import BadInput

    if not text:
        return ()
    try:
        edges = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise BadInput(f"--speed-bins: expected a comma list of speeds in m/s, got {text!r}") from None
    if not all(math.isfinite(e) and e > 0 for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
        raise BadInput(f"--speed-bins: expected strictly increasing positive speeds in m/s, got {text!r}")
    return edges


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sumo_uasmpc.cli import BadInput

    names = _predictor_names(args.predictors)
    horizon = _horizon_name(args.horizon)
    checkpoints = _checkpoint_args(args.checkpoint)
    if args.objective not in ("ece", "nll"):
        raise BadInput(f"--objective: must be ece or nll, got {args.objective!r}")
    if args.method not in ("scale", "levels"):
        raise BadInput(f"--method: must be scale or levels, got {args.method!r}")
    if not 0.0 < args.level < 1.0:
        raise BadInput(f"--level: must be in (0, 1), got {args.level}")
    if args.knots < 3:
        raise BadInput(f"--knots: must be >= 3, got {args.knots}")
    edges = _speed_bins(args.speed_bins)
    if edges and args.method != "scale":
        raise BadInput("--speed-bins: only with --method scale")
    _check_eval_numbers(args, ((args.samples, "--samples"),))
    _calibration_targets(names, horizon, checkpoints, args.cv_calibration)
    from sumo_uasmpc.prediction.recalibrate import calibrate_predictor

    batch = _load_eval_split(args, "val", horizon)
    _torch_threads(names, args.threads)
    for name in names:
        try:
            cal, where = calibrate_predictor(name, batch, checkpoints.get(name), args.objective, args.samples,
                                             args.seed, data=str(args.data), cv_file=args.cv_calibration,
                                             progress=not args.quiet, method=args.method, level=args.level,
                                             knots=args.knots, speed_edges=edges)
        except (FileNotFoundError, ValueError) as exc:
            raise BadInput(str(exc)) from None
        m = cal.metrics
        kind = f", level map): factors at p = {cal.level:g}" if cal.level is not None else "): factors"
        if cal.speed_edges:
            kind += " per speed bin " + ", ".join(
                f"[{lo:g}, {hi:g}) m/s: {' '.join(f'{v:.3g}' for v in row)}"
                for lo, hi, row in zip((0.0, *cal.speed_edges), (*cal.speed_edges, float("inf")), cal.bin_scales)
            ) + "; pooled"
        print(f"{name} ({horizon}{kind} {' '.join(f'{v:.3g}' for v in cal.scales)}; validation ECE "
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
    ds.add_argument("--splits", help="comma list of the splits to build (default all); the split is the one of "
                    "all the sources, e.g. --suite FILE --seeds 1000-1011 --splits test")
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
    tr.add_argument("--seed", type=int, help="training seed: initial weights, batches and the training "
                    "subset (overrides the config's train.seed)")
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
    ev.add_argument("--alphas", help="also ECE with the covariances scaled by each alpha, e.g. 0.25,0.5,1,2,4")
    ev.add_argument("--ece-alpha", type=Path, metavar="FILE",
                    help="with --alphas: add this horizon's ECE-by-alpha curves to FILE (JSON, created or updated)")
    ev.set_defaults(handler=_cmd_evaluate)

    ca = subparsers.add_parser("calibrate", help="fit a per-step recalibration on the validation split")
    _eval_arguments(ca)
    ca.add_argument("--method", default="scale", help="scale (default: one covariance factor per step) or levels "
                    "(a map of the HDR levels per step; the planner gets the factors of its chance level)")
    ca.add_argument("--objective", default="ece", help="scale method: ece (default) or nll, minimised per step")
    ca.add_argument("--level", type=float, default=0.95, help="levels method: the chance level whose factors "
                    "are stored (a run derives them at its planner.p)")
    ca.add_argument("--knots", type=int, default=101, help="levels method: knots of each step's map")
    ca.add_argument("--samples", type=int, default=200, help="draws per step for the mixture levels of the fit")
    ca.add_argument("--speed-bins", metavar="EDGES", help="scale method: fit the factors per bin of the agent's "
                    "current speed, bin edges in m/s, e.g. 0.5,5 (standing, slow, moving); default one bin")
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
