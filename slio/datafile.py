"""The data-file convention of ``spectra/`` (spectra/README.md), read with numpy alone.

* CSV: leading lines ``# key: value`` (the provenance: at least ``source``, ``units``, ``licence``,
  ``kind`` = measured | modelled, and ``how`` for modelled data), then a header whose first column
  is ``wavelength_nm`` (strictly increasing), then comma-separated numeric rows.
* TOML: the same keys in a ``[provenance]`` table.

Files are parsed from their text (``parse_*``), so that a file recorded inside a frame is read the
same way as the file itself. Every error is a ``DataFileError`` naming the file, the field (line and
column for a CSV), what was expected and what was found.
"""
from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import zip_longest
from pathlib import Path
from typing import Any

import numpy as np

from slio.errors import InputError

__all__ = ["DataFileError", "SpectralTable", "spectra_dir", "PROVENANCE_KEYS", "KINDS", "parse_toml",
           "require_keys", "check_provenance", "read_provenance", "parse_csv_table", "load_csv_table",
           "is_number"]

PROVENANCE_KEYS = ("source", "units", "licence", "kind")
KINDS = ("measured", "modelled")


def spectra_dir() -> Path:
    """The spectral data directory: ``$SLSIM_SPECTRA_DIR`` if set, else ``spectra/`` of this source tree."""
    env = os.environ.get("SLSIM_SPECTRA_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "spectra"


class DataFileError(InputError):
    """A data file that does not follow the convention; names the file, field, expected and got."""

    def __init__(self, source: str | Path, field: str, expected: str, got: object) -> None:
        self.source, self.field = str(source), field
        super().__init__(f"{self.source}: {field}: expected {expected}, got {got}")


@dataclass(frozen=True, eq=False)
class SpectralTable:
    """A CSV data file: ``values`` (L, C) at ``wavelength_nm`` (L,), one column per label."""

    wavelength_nm: np.ndarray
    values: np.ndarray
    labels: tuple[str, ...]
    provenance: dict[str, str]
    name: str

    def column(self, label: str) -> np.ndarray:
        """(L,) the values of one column."""
        return self.values[:, self.labels.index(label)]


def is_number(value: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DataFileError(source, "(syntax)", "valid TOML", str(err)) from None


def require_keys(source: str, where: str, table: Any, keys: Sequence[str]) -> None:
    """Raise unless ``table`` is a dict holding exactly ``keys`` (no missing, no unknown)."""
    if not isinstance(table, dict):
        raise DataFileError(source, where, "a table", repr(table))
    for key in table:  # unknown first, so a misspelling is reported under its own name
        if key not in keys:
            raise DataFileError(source, f"{where}.{key}", f"only the fields {list(keys)}", f"unknown field {key!r}")
    for key in keys:
        if key not in table:
            raise DataFileError(source, f"{where}.{key}", "a value", "nothing (missing)")


def _csv_header(text: str, source: str) -> tuple[dict[str, str], int, list[str]]:
    """Split a CSV into its ``# key: value`` provenance, its line count, and the other lines."""
    lines = text.splitlines()
    prov: dict[str, str] = {}
    n = 0
    while n < len(lines) and lines[n].startswith("#"):
        key, sep, value = lines[n][1:].partition(":")
        key = key.strip()
        if not sep or not key or key in prov:
            raise DataFileError(source, f"line {n + 1}", "'# key: value' with a new key", repr(lines[n]))
        prov[key] = value.strip()
        n += 1
    return prov, n, lines[n:]


def check_provenance(prov: Any, source: str) -> dict[str, str]:
    """``prov`` if it holds non-empty ``source``, ``units``, ``licence``, ``kind`` (measured | modelled)
    and, when kind is modelled, ``how``."""
    if not isinstance(prov, dict):
        raise DataFileError(source, "provenance", "a table", repr(prov))
    required = PROVENANCE_KEYS + (("how",) if prov.get("kind") == "modelled" else ())
    for key in required:
        value = prov.get(key)
        if not isinstance(value, str) or not value.strip():
            raise DataFileError(source, f"provenance.{key}", "a non-empty string", repr(value))
    if prov["kind"] not in KINDS:
        raise DataFileError(source, "provenance.kind", f"one of {list(KINDS)}", repr(prov["kind"]))
    return prov


def read_provenance(path: str | Path) -> dict[str, str]:
    """Provenance of a data file: CSV ``# key: value`` lines or the TOML ``[provenance]`` table."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".csv":
        prov = _csv_header(text, str(path))[0]
    else:
        prov = parse_toml(text, str(path)).get("provenance", {})
    return check_provenance(prov, str(path))


def _parse_number(source: str, field: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise DataFileError(source, field, "a finite number", repr(text))
    return value


def parse_csv_table(text: str, source: str, columns: Sequence[str] | None = None) -> SpectralTable:
    """A CSV's text -> SpectralTable. ``columns``, if given, is the exact header required; ``source``
    names the file in errors."""
    prov, n_header, lines = _csv_header(text, source)
    check_provenance(prov, source)
    first = n_header + 1  # line number of the column header
    header = [name.strip() for name in lines[0].split(",")] if lines else []
    expected = list(columns) if columns is not None else ["wavelength_nm", *header[1:]]
    for i, (want, got) in enumerate(zip_longest(expected, header), start=1):
        if want != got:
            raise DataFileError(source, f"line {first}, column {i}", f"{want!r} (columns {expected})", repr(got))
    if len(header) < 2 or len(set(header)) != len(header):
        raise DataFileError(source, f"line {first} (columns)", "at least 2 unique column names", header)
    rows = []
    for number, line in enumerate(lines[1:], start=first + 1):
        fields = [field.strip() for field in line.split(",")]
        if len(fields) != len(header):
            raise DataFileError(source, f"line {number}", f"{len(header)} comma-separated values", len(fields))
        rows.append([_parse_number(source, f"line {number}, column {col}", field)
                     for col, field in zip(header, fields, strict=True)])
    data = np.array(rows).reshape(-1, len(header))
    if len(data) < 2:
        raise DataFileError(source, "data rows", "at least 2", len(data))
    steps = np.diff(data[:, 0])
    if np.any(steps <= 0):
        bad = int(np.argmax(steps <= 0)) + 1
        raise DataFileError(source, f"line {first + 1 + bad}, column wavelength_nm", "strictly increasing wavelengths",
                            f"{data[bad, 0]:g} after {data[bad - 1, 0]:g}")
    return SpectralTable(wavelength_nm=data[:, 0], values=data[:, 1:], labels=tuple(header[1:]), provenance=prov,
                         name=Path(source).stem)


def load_csv_table(path: str | Path, columns: Sequence[str] | None = None) -> SpectralTable:
    """Read a CSV data file (``parse_csv_table``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataFileError(path, "(file)", "a readable file", exc.strerror or str(exc)) from None
    return parse_csv_table(text, str(path), columns)
