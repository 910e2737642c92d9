"""torch settings the closed loop and the workers need, kept where torch is allowed (prediction/).

torch is imported inside each function, so importing this module never loads it, and
``seed`` is a no-op unless torch is already imported (a constant-velocity run never loads it).
"""

from __future__ import annotations

import sys
from pathlib import Path


def one_thread() -> None:
    """One intra-op thread: the ~50k-parameter models run fastest so (5 ms for 8 agents),
    and torch's default of a thread per core made each closed-loop step ~300 ms by contending
    with SUMO and IPOPT on a 2-core machine."""
    import torch

    torch.set_num_threads(1)


def seed(value: int) -> None:
    """torch's global seed, if torch is loaded in this process."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(value)


def set_threads(n: int) -> None:
    """torch's intra-op thread count (training and evaluation choose it in their configs)."""
    import torch

    torch.set_num_threads(int(n))


def version() -> str:
    """The torch version string, recorded in checkpoints."""
    import torch

    return str(torch.__version__)


def annotate_checkpoint(path: Path | str, info: dict) -> None:
    """Add a plain-data ``training`` record to checkpoint ``path`` (``training.update_checkpoint``:
    an atomic rewrite through a temporary file beside it; ValueError naming the file if it is
    not a readable checkpoint)."""
    from sumo_uasmpc.prediction.training import update_checkpoint

    update_checkpoint(Path(path), training=info)
