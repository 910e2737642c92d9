"""What every validated file model shares: the strict base model and the one way a pydantic
``ValidationError`` becomes a one-line error (the field path and a message).

Run configs (``run``), training configs (``training``) and the scenario generator's files
(``scenario_files``) all derive from :class:`Strict` and report through :func:`first_problem`,
so that a bad value reads the same in every file the tool takes: ``FILE: FIELD: message``.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, ValidationError

__all__ = ["FieldProblem", "Strict", "field_path", "first_problem"]


class Strict(BaseModel):
    """Unknown keys are errors, validated objects are frozen, and every number is finite
    (``.inf`` and ``.nan`` are refused: bounds alone would let ``.nan`` through)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class FieldProblem(ValueError):
    """Raised by a cross-field check: the bad ``field`` (relative to the model) and why."""

    def __init__(self, field: str, message: str) -> None:
        self.field, self.message = field, message
        super().__init__(f"{field}: {message}")


def field_path(loc: tuple) -> str:
    """A pydantic location as a field path: ``('scenarios', 3, 'seed')`` -> ``scenarios[3].seed``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def first_problem(exc: ValidationError) -> tuple[str, str]:
    """(field path, message) of the first problem of ``exc``.

    A cross-field check may raise an error with its own ``field`` and ``message`` attributes
    (``scenarios.errors.FieldError``): its field extends the path. A key the model does not
    have is an 'unknown key'; a bad scalar input is quoted in the message."""
    err = exc.errors()[0]
    field = field_path(tuple(err["loc"]))
    cause = (err.get("ctx") or {}).get("error")
    sub, message = getattr(cause, "field", None), getattr(cause, "message", None)
    if isinstance(sub, str) and isinstance(message, str):
        return (f"{field}.{sub}" if field else sub), message
    if err["type"] == "extra_forbidden":
        return field, "unknown key"
    msg = str(err["msg"]).removeprefix("Value error, ")
    if "input" in err and not isinstance(err["input"], dict) and err["type"] != "value_error":
        msg = f"{msg} (got {err['input']!r})"
    return field, msg
