"""Validation helpers shared by every config loader (TOML scenes, filter sets, render settings).

Every error names the file, the field, what was expected and what was found, so a user can fix
the input without reading the code.
"""
from __future__ import annotations

import difflib
import json
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """Bad user input: the message names the file and the field (``file: field: expected ..., got ...``)."""


def where(source: str, field: str) -> str:
    """``"scenes/plane.toml: shapes[0].albedo"`` style location for error messages."""
    return f"{source}: {field}" if field else source


def check_keys(table: Mapping[str, Any], *, source: str, section: str,
               required: Sequence[str], optional: Sequence[str] = ()) -> None:
    """Raise ConfigError for a missing required key or an unknown (e.g. misspelt) key."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where(source, section)}: expected a table, got {type(table).__name__}")
    prefix = f"{section}." if section else ""
    known = set(required) | set(optional)
    for key in table:  # unknown keys first: a misspelt key is also a missing one
        if key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"expected one of: {', '.join(sorted(known))}"
            raise ConfigError(f"{where(source, prefix + str(key))}: unknown field ({hint})")
    for key in required:
        if key not in table:
            raise ConfigError(f"{where(source, prefix + key)}: required field is missing")


def as_float(value: Any, *, source: str, field: str, minimum: float | None = None,
             maximum: float | None = None, strict_min: bool = False) -> float:
    """A number within bounds, else ConfigError naming ``source: field``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where(source, field)}: expected a number, got {value!r}")
    value = float(value)
    if minimum is not None and (value <= minimum if strict_min else value < minimum):
        bound = ">" if strict_min else ">="
        raise ConfigError(f"{where(source, field)}: expected a number {bound} {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{where(source, field)}: expected a number <= {maximum}, got {value}")
    return value


def as_int(value: Any, *, source: str, field: str, minimum: int | None = None) -> int:
    """An integer >= minimum, else ConfigError naming ``source: field``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where(source, field)}: expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where(source, field)}: expected an integer >= {minimum}, got {value}")
    return value


def as_vector(value: Any, *, source: str, field: str, length: int) -> tuple[float, ...]:
    """A list of ``length`` numbers, else ConfigError naming ``source: field``."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ConfigError(f"{where(source, field)}: expected a list of {length} numbers, got {value!r}")
    return tuple(as_float(v, source=source, field=f"{field}[{i}]") for i, v in enumerate(value))


def read_toml(path: str | Path, *, what: str = "file", where: str = "") -> dict:
    """Parse a TOML file; ConfigError ``"<where>: <path>: <what> not found"`` / ``"... not valid TOML (...)"``."""
    path = Path(path)
    prefix = f"{where}: " if where else ""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{prefix}{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{prefix}{path}: not valid TOML ({exc})") from None


def read_json(path: str | Path, *, error: type[Exception] = ConfigError, not_found: str = "not found") -> Any:
    """Parse a JSON file; ``error("<path>: <not_found>")`` when absent, ``error("<path>: not valid JSON (...)")``
    when unreadable or malformed."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {not_found}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None
