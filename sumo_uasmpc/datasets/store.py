"""A dataset folder on disk: ``shards/<source>.<horizon>.npz`` and ``manifest.json``.

No SUMO here: training, evaluation and calibration read datasets through this module only.
Shards and the manifest are written atomically (a temporary file beside them, then a rename);
a damaged manifest or shard read by :func:`load_manifest` / :func:`load_split` is one
``ValueError`` naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from sumo_uasmpc.datasets.sources import SPLITS
from sumo_uasmpc.files import write_bytes
from sumo_uasmpc.prediction.features import TrajectoryBatch

__all__ = ["DATASET_FORMAT", "HORIZONS", "MANIFEST_NAME", "load_manifest", "load_split", "save_batch",
           "shard_path", "write_manifest"]

MANIFEST_NAME = "manifest.json"
DATASET_FORMAT = 2
#: Horizon name -> (future dt [s], future steps): the paper's 3 s and 8 s horizons.
HORIZONS: dict[str, tuple[float, int]] = {"short": (0.3, 10), "long": (0.8, 10)}


def shard_path(out: Path, source_name: str, horizon: str) -> Path:
    """Where the samples of one source and horizon live."""
    return Path(out) / "shards" / f"{source_name}.{horizon}.npz"


def save_batch(batch: TrajectoryBatch, path: Path) -> None:
    """``batch.save_npz`` (atomic: readers never see a partial shard)."""
    batch.save_npz(Path(path))


def write_manifest(out: Path, manifest: dict) -> dict:
    """Write ``manifest.json`` atomically; returns ``manifest``."""
    write_bytes(Path(out) / MANIFEST_NAME, json.dumps(manifest, indent=2).encode() + b"\n")
    return manifest


def load_manifest(data_dir: Path) -> dict:
    """The manifest of a dataset folder. FileNotFoundError naming it if absent; ValueError
    naming it if it is not readable JSON, not a manifest written by ``sumo-uasmpc dataset``
    (the fields training, evaluation and resuming read are checked), or of another format."""
    path = Path(data_dir) / MANIFEST_NAME
    if not path.is_file():
        raise FileNotFoundError(f"no dataset manifest at {path} (build it with `sumo-uasmpc dataset`)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or bad UTF-8
        raise ValueError(f"{path}: not a readable dataset manifest ({' '.join(str(exc).split())[:200]})") from None
    got = manifest.get("format") if isinstance(manifest, dict) else None
    if isinstance(got, int) and not isinstance(got, bool) and got != DATASET_FORMAT:
        raise ValueError(f"{path}: dataset format {got} is not this code's {DATASET_FORMAT}; rebuild the dataset")
    if not (got == DATASET_FORMAT and _well_formed(manifest)):
        raise ValueError(f"{path}: not a dataset manifest written by `sumo-uasmpc dataset`")
    return manifest


def _well_formed(manifest: dict) -> bool:
    """The fields every reader of a manifest relies on have their types."""
    def entry_ok(e: object) -> bool:
        return (isinstance(e, dict) and isinstance(e.get("source"), str) and e.get("split") in SPLITS
                and isinstance(e.get("samples"), dict)
                and all(isinstance(v, int) and not isinstance(v, bool) for v in e["samples"].values()))

    return (isinstance(manifest.get("sources"), list) and isinstance(manifest.get("config"), dict)
            and isinstance(manifest["config"].get("feature"), dict) and all(entry_ok(e) for e in manifest["sources"]))


def load_split(data_dir: Path, split: str, horizon: str, max_samples: Optional[int] = None,
               seed: int = 0) -> TrajectoryBatch:
    """All samples of ``split`` ('train' | 'val' | 'test') at ``horizon`` ('short' | 'long') of
    the dataset in ``data_dir``, concatenated in manifest order. ``max_samples``: a seeded
    random subset of about that many, drawn shard by shard (the same share of every shard) so
    that the whole split is never in memory at once. ValueError if there are none."""
    if split not in SPLITS or horizon not in HORIZONS:
        raise ValueError(f"split must be one of {SPLITS} and horizon one of {tuple(HORIZONS)}, "
                         f"got {split!r}, {horizon!r}")
    manifest = load_manifest(data_dir)
    entries = [e for e in manifest["sources"] if e["split"] == split and e["samples"].get(horizon, 0) > 0]
    if not entries:
        raise ValueError(f"{data_dir}: no {split} samples for the {horizon} horizon")
    total = sum(e["samples"][horizon] for e in entries)
    share = 1.0 if max_samples is None or max_samples >= total else max_samples / total
    rng = np.random.default_rng(seed)
    parts = []
    for e in entries:
        batch = TrajectoryBatch.load_npz(shard_path(data_dir, e["source"], horizon))
        if share < 1.0:
            keep = min(len(batch), int(round(share * len(batch))))
            batch = batch.select(np.sort(rng.choice(len(batch), keep, replace=False)))
        parts.append(batch)
    return TrajectoryBatch.concat(parts)
