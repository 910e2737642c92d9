"""torch settings the closed loop and the workers need, kept where torch is allowed (prediction/).

Both functions are no-ops unless torch is importable and (for ``seed``) already imported, so
a constant-velocity run never loads torch.
"""

from __future__ import annotations

import sys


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
