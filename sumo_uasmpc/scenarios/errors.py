"""The errors of bad scenario input.

``ScenarioError`` is the one error the scenario code raises for bad input (a suite file, a
``scenario.yaml``, a network, an edge id, a density): one line naming the file and the field,
which the CLI prints and turns into exit status 2. It is a ``ConfigError``, so every caller that
handles bad configs handles it too. ``FieldError`` is a bad value found where the file is not
known yet (the layout catalogue checking geometry); the file models add the file and the field
path around it.
"""

from __future__ import annotations

from sumo_uasmpc.config.base import FieldProblem
from sumo_uasmpc.config.run import ConfigError

__all__ = ["FieldError", "ScenarioError"]


class ScenarioError(ConfigError):
    """A bad scenario input: the file, the offending field, and what is wrong.

    ``str()`` is one line, ``"<file>: <field>: <message>"``, suitable for a CLI error
    (exit status 2).
    """

    def __init__(self, file: object, field: str, message: str) -> None:
        self.file = str(file)
        super().__init__(self.file, field, " ".join(str(message).split()))  # one line, whatever the cause


#: A bad value found where the file is not known yet: the config package's cross-field error.
FieldError = FieldProblem
