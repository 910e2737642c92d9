"""Reading YAML files whose top level must be a mapping (configs, sweep, training, suite and
scenario files), with one error path: the caller's ``error(message)`` builds the exception, so
every message names the caller's own file and field."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import yaml


def read_mapping(path: Path, error: Callable[[str], Exception]) -> dict[str, Any]:
    """The top-level mapping of the YAML file ``path`` ({} for an empty file).

    Raises ``error(message)`` when the file cannot be read, is not valid YAML, or its top level
    is not a mapping.
    """
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise error(f"not valid YAML: {' '.join(str(exc).split())}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise error("top level must be a mapping")
    return data
