"""Reading and checking user input: TOML/JSON files and the fields in them.

Every error names the file, the field, what was expected and what was found, so a user can fix
the input without reading the code. Used by every loader of both packages (scenes, tissues,
probes, cameras, sensors, filter sets, sweeps, suites, calibrations).
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from slio.errors import InputError

__all__ = ["ConfigError", "where", "check_keys", "as_float", "as_int", "as_vector", "read_text", "read_toml",
           "read_json", "typed_fields", "check_finite_fields"]


class ConfigError(InputError):
    """A bad field of a configuration file or table (``file: field: expected ..., got ...``)."""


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
    """A finite number within bounds, else ConfigError naming ``source: field`` (NaN and inf are never
    a valid input: every comparison with NaN is false, so a bound alone would let it through)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where(source, field)}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{where(source, field)}: expected a finite number, got {value}")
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


def check_finite_fields(config: Any, section: str) -> None:
    """ConfigError ``section.field: expected finite numbers`` for any float field of the dataclass
    ``config`` (or any float in a tuple field) that is NaN or infinite."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        numbers = value if isinstance(value, tuple) else (value,)
        flat = [v for item in numbers for v in (item if isinstance(item, tuple) else (item,))]
        if any(isinstance(v, float) and not math.isfinite(v) for v in flat):
            raise ConfigError(f"{section}.{f.name}: expected finite numbers, got {value!r}")


def read_text(path: str | Path, *, what: str = "file", where: str = "", error: type[Exception] = ConfigError) -> str:
    """A text file's content; ``error("<where>: <path>: <what> not found")`` or "... cannot read (...)"."""
    path = Path(path)
    prefix = f"{where}: " if where else ""
    try:
        return path.read_text()
    except FileNotFoundError:
        raise error(f"{prefix}{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{prefix}{path}: cannot read {what} ({exc})") from None


def read_toml(path: str | Path, *, what: str = "file", where: str = "") -> dict:
    """Parse a TOML file; ConfigError ``"<where>: <path>: <what> not found"`` / ``"... not valid TOML (...)"``."""
    text = read_text(path, what=what, where=where)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        prefix = f"{where}: " if where else ""
        raise ConfigError(f"{prefix}{path}: not valid TOML ({exc})") from None


def read_json(path: str | Path, *, error: type[Exception] = ConfigError, not_found: str = "not found") -> Any:
    """Parse a JSON file; ``error("<path>: <not_found>")`` when absent, ``error("<path>: not valid JSON (...)")``
    when unreadable or malformed."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {not_found}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None


def typed_fields(cls, table: Mapping[str, Any], *, source: str, section: str, skip: Sequence[str] = ()) -> dict:
    """The fields of dataclass ``cls`` given in ``table`` (minus ``skip``), type-checked by their
    annotation (int, float, str, bool, or "X | None"): a keyword dict for ``cls(**...)``, whose own
    checks then test the ranges. An unknown key is a ConfigError naming ``source: section.key``."""
    types = {f.name: str(f.type) for f in dataclasses.fields(cls) if f.name not in skip}
    check_keys(table, source=source, section=section, required=(), optional=tuple(types))
    values = {}
    for key, value in table.items():
        field = f"{section}.{key}" if section else key
        kind, nullable = types[key].removesuffix(" | None"), types[key].endswith(" | None")
        if value is None and nullable:
            pass
        elif kind == "float":
            value = as_float(value, source=source, field=field)
        elif kind == "int":
            value = as_int(value, source=source, field=field)
        elif kind == "bool" and not isinstance(value, bool):
            raise ConfigError(f"{where(source, field)}: expected true or false, got {value!r}")
        elif kind == "str" and not isinstance(value, str):
            raise ConfigError(f"{where(source, field)}: expected a string, got {value!r}")
        values[key] = value
    return values
