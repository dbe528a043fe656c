"""Camera filter curves for the decoder, read without the simulator.

A filter set is C channel transmission curves on a wavelength grid (nm), channels in band order.
Sources:

* ``load_filter_csv(path)``: a CSV with a ``wavelength_nm`` column and one column per channel
  (lines starting with ``#`` are comments, as in slsim's ``spectra/``), channels in column order;
* ``load_filter_toml(path)``: a TOML ``[[band]]`` list (name, centre_nm, fwhm_nm, peak, shape),
  T(x) = peak exp(-ln2 |2 (x - c) / fwhm|^(2m)), m = 1 "gaussian", 4 "flat_top" (slsim's band model);
* ``resolve_filter_set(spec)``: "rgb" (``spectra/rgb_nikon_d5100_npl.csv``, columns red, green,
  blue, returned in channel order blue, green, red), "ms8" (``spectra/ms8_filters.toml``) or a
  path; ``filters_from_record`` does the same for a frame record's ``filter_set`` (whose file
  text, when recorded, is used instead of the path).

The spectra directory is ``$SLSIM_SPECTRA_DIR`` if set, else ``spectra/`` next to this package.
"""
from __future__ import annotations

import os
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FilterCurves", "FilterError", "load_filter_csv", "load_filter_toml", "resolve_filter_set",
           "filters_from_record", "spectra_dir"]

_SHAPE_ORDER = {"gaussian": 1, "flat_top": 4}
_TOML_GRID_NM = np.arange(380.0, 780.5, 1.0)


class FilterError(ValueError):
    """An unreadable filter description; the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class FilterCurves:
    """names : C channel names; wavelength_nm : (L,) increasing; transmission : (C, L) >= 0."""

    names: tuple[str, ...]
    wavelength_nm: np.ndarray
    transmission: np.ndarray
    source: str = ""

    @property
    def n_channels(self) -> int:
        return len(self.names)

    def response(self, wavelength_nm) -> np.ndarray:
        """(N,) wavelengths -> (N, C) channel response to a narrow band at each wavelength (linear
        interpolation of the curves, 0 outside them)."""
        wl = np.atleast_1d(np.asarray(wavelength_nm, dtype=np.float64))
        return np.stack([np.interp(wl, self.wavelength_nm, t, left=0.0, right=0.0) for t in self.transmission],
                        axis=1)


def spectra_dir() -> Path:
    env = os.environ.get("SLSIM_SPECTRA_DIR")
    return Path(env) if env else Path(__file__).resolve().parent.parent / "spectra"


def _number(path, where, text) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FilterError(f"{path}: {where}: expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise FilterError(f"{path}: {where}: expected a finite number, got {text!r}")
    return value


def load_filter_csv(path) -> FilterCurves:
    """CSV curves: header ``wavelength_nm,<channel>,...``; '#' lines are comments."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise FilterError(f"{path}: cannot read ({exc.strerror or exc})") from None
    lines = [(n, ln.strip()) for n, ln in enumerate(text.splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise FilterError(f"{path}: no header line (expected wavelength_nm,<channel>,...)")
    n0, head = lines[0]
    header = [h.strip() for h in head.split(",")]
    if header[0] != "wavelength_nm":
        raise FilterError(f"{path}: line {n0}, column 1: expected 'wavelength_nm', got {header[0]!r}")
    if len(header) < 2 or len(set(header)) != len(header) or any(not h for h in header):
        raise FilterError(f"{path}: line {n0}: expected wavelength_nm and at least one uniquely named channel, "
                          f"got {header}")
    rows = []
    for n, ln in lines[1:]:
        fields = [f.strip() for f in ln.split(",")]
        if len(fields) != len(header):
            raise FilterError(f"{path}: line {n}: expected {len(header)} comma-separated values, got {len(fields)}")
        rows.append([_number(path, f"line {n}, column {h}", f) for h, f in zip(header, fields)])
    if len(rows) < 2:
        raise FilterError(f"{path}: expected at least 2 data rows, got {len(rows)}")
    data = np.array(rows)
    if np.any(np.diff(data[:, 0]) <= 0):
        raise FilterError(f"{path}: column wavelength_nm: expected strictly increasing wavelengths")
    t = data[:, 1:].T
    if np.any(t < 0):
        raise FilterError(f"{path}: transmission: expected values >= 0")
    return FilterCurves(names=tuple(header[1:]), wavelength_nm=data[:, 0], transmission=t, source=str(path))


def load_filter_toml(path) -> FilterCurves:
    """TOML band list ([[band]] tables) -> curves on a 1 nm grid, 380-780 nm."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise FilterError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise FilterError(f"{path}: not valid TOML ({exc})") from None
    bands = data.get("band")
    if not isinstance(bands, list) or not bands:
        raise FilterError(f"{path}: band: expected a non-empty [[band]] array of tables")
    names, curves = [], []
    for i, b in enumerate(bands):
        for key in ("name", "centre_nm", "fwhm_nm"):
            if key not in b:
                raise FilterError(f"{path}: band[{i}].{key}: missing")
        shape = b.get("shape", "gaussian")
        if shape not in _SHAPE_ORDER:
            raise FilterError(f"{path}: band[{i}].shape: expected one of {list(_SHAPE_ORDER)}, got {shape!r}")
        c, w, peak = float(b["centre_nm"]), float(b["fwhm_nm"]), float(b.get("peak", 1.0))
        if not w > 0 or not peak > 0:
            raise FilterError(f"{path}: band[{i}]: fwhm_nm and peak must be > 0")
        u = np.abs(2.0 * (_TOML_GRID_NM - c) / w)
        curves.append(peak * np.exp(-np.log(2.0) * u ** (2 * _SHAPE_ORDER[shape])))
        names.append(str(b["name"]))
    return FilterCurves(names=tuple(names), wavelength_nm=_TOML_GRID_NM.copy(), transmission=np.array(curves),
                        source=str(path))


def _load_path(path) -> FilterCurves:
    path = Path(path)
    if path.suffix == ".csv":
        return load_filter_csv(path)
    if path.suffix == ".toml":
        return load_filter_toml(path)
    raise FilterError(f"{path}: filter file: expected a .csv curve file or a .toml band list")


def resolve_filter_set(spec: str) -> FilterCurves:
    """"rgb", "ms8" (the simulator's shipped sets, read from the spectra directory) or a file path."""
    if spec == "rgb":
        c = load_filter_csv(spectra_dir() / "rgb_nikon_d5100_npl.csv")
        order = ("blue", "green", "red")
        missing = [n for n in order if n not in c.names]
        if missing:
            raise FilterError(f"{c.source}: columns: expected red, green, blue, missing {missing}")
        idx = [c.names.index(n) for n in order]
        return FilterCurves(names=order, wavelength_nm=c.wavelength_nm, transmission=c.transmission[idx],
                            source="rgb")
    if spec == "ms8":
        c = load_filter_toml(spectra_dir() / "ms8_filters.toml")
        return FilterCurves(names=c.names, wavelength_nm=c.wavelength_nm, transmission=c.transmission, source="ms8")
    return _load_path(spec)


def filters_from_record(filter_record: dict, *, where: str = "frame.json: record.filter_set") -> FilterCurves:
    """The filter set of a frame record: {"spec": "rgb"|"ms8"|path|"equal:N..."[, "file_text", "file_suffix"]}
    (a generated set's record holds its TOML text; "file_suffix" defaults to the spec's)."""
    if not isinstance(filter_record, dict) or "spec" not in filter_record:
        raise FilterError(f"{where}.spec: missing")
    spec = str(filter_record["spec"])
    text = filter_record.get("file_text")
    if text is None or spec in ("rgb", "ms8"):
        return resolve_filter_set(spec)
    suffix = str(filter_record.get("file_suffix", Path(spec).suffix))
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / f"filters{suffix}"
        p.write_text(text)
        try:
            c = _load_path(p)
        except FilterError as exc:
            raise FilterError(str(exc).replace(str(p), f"{where}.file_text ({spec})")) from None
    return FilterCurves(names=c.names, wavelength_nm=c.wavelength_nm, transmission=c.transmission, source=spec)
