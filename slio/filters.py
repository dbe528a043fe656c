"""Camera filter sets: the spectral response of each output channel, in band order.

A filter set is what a filter-ablation study varies, and what the decoder must know of the camera:

* ``"rgb"``: the Bayer camera's whole-camera sensitivities (``spectra/rgb_nikon_d5100_npl.csv``,
  channels blue, green, red; QE included: ``kind = "sensitivity"``);
* ``"ms8"``: the 8-band filter wheel (``spectra/ms8_filters.toml``);
* ``"equal:N"`` / ``"equal:N:FWHM_NM"``: N modelled gaussian bands equally spaced over the source's
  420-750 nm (``equal_bands``);
* a ``.toml`` band list or a ``.csv`` of curves (the ``spectra/`` convention, slio.datafile).

The band model (spectra/README.md): ``T(x) = peak exp(-ln2 |2 (x - centre_nm) / fwhm_nm|^(2 m))``,
m = 1 "gaussian", m = 4 "flat_top", so that T = peak / 2 at centre +- FWHM / 2 for both. Curves are
transmissions (or relative sensitivities) in [0, 1]. Files are parsed from their text, so a frame's
recorded filter set (``FilterSet.record``: the spec and, for a file or ``equal:N``, its text) reads
exactly as the file did. Every error is an InputError naming the file and the field.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from slio.datafile import (DataFileError, check_provenance, is_number, parse_csv_table, parse_toml, require_keys,
                           spectra_dir)
from slio.errors import InputError

__all__ = ["FilterSet", "FilterError", "load_filter_set", "filter_set_from_record", "BUILTIN_FILTER_SETS",
           "bandpass_transmission", "parse_band_list", "equal_bands", "equal_bands_toml", "band_list_toml",
           "EQUAL_BANDS_RANGE_NM", "BAND_GRID_NM", "SHAPE_ORDERS", "resample"]

#: the shipped sets: name -> (file in spectra/, kind)
BUILTIN_FILTER_SETS = {"rgb": ("rgb_nikon_d5100_npl.csv", "sensitivity"), "ms8": ("ms8_filters.toml", "transmission")}
RGB_CHANNELS = ("blue", "green", "red")  # band order of "rgb" (the file's columns are red, green, blue)
BAND_GRID_NM = np.arange(380.0, 781.0)  # 1 nm grid on which a band list is tabulated
SHAPE_ORDERS = {"gaussian": 1, "flat_top": 4}  # super-Gaussian order m per shape
#: A band's width, nm: at least the band grid's 1 nm step (a narrower band is not resolved there), at most
#: 400 nm (the whole visible range: wider is no band at all).
MIN_FWHM_NM, MAX_FWHM_NM = 1.0, 400.0
#: Two channels whose curves make a smaller angle than this respond alike: no decoder can tell their
#: colours apart (cosine 0.999: 2.6 deg; neighbouring ms8 bands: cosine 0.41; equal:8:400, the widest
#: ablation: 0.985).
MAX_CHANNEL_COSINE = 0.999
#: The source's band (paper: 420-750 nm supercontinuum), over which equal_bands spreads its bands.
EQUAL_BANDS_RANGE_NM = (420.0, 750.0)


class FilterError(InputError):
    """A filter set that cannot be used; names the file (or spec) and the field."""


@dataclass(frozen=True, eq=False)
class FilterSet:
    """Channel responses.

    ``spec`` : how it was specified ("rgb", "ms8", "equal:N[:FWHM_NM]" or a file path).
    ``names`` : C channel names, in band order. ``wavelength_nm`` : (L,) increasing, nm.
    ``transmission`` : (C, L) float64 in [0, 1], each channel's response at ``wavelength_nm``.
    ``kind`` : "transmission" (filters before a bare sensor, whose QE the sensor model adds) or
    "sensitivity" (whole-camera curves that include the silicon's QE, as "rgb").
    ``record`` : what a frame records of the set ({"spec"}, plus "file_text" and "file_suffix" for a
    file or a generated set), from which ``filter_set_from_record`` reads it back.
    """

    spec: str
    names: tuple[str, ...]
    wavelength_nm: np.ndarray
    transmission: np.ndarray
    kind: str = "transmission"
    record: dict = field(default_factory=dict)

    @property
    def n_channels(self) -> int:
        return len(self.names)

    @property
    def source(self) -> str:
        """The spec, for messages."""
        return self.spec

    @property
    def peak_wavelength_nm(self) -> np.ndarray:
        """(C,) wavelength of each channel's maximum response, nm (the first of equal maxima)."""
        return self.wavelength_nm[np.argmax(self.transmission, axis=1)]

    def response(self, wavelength_nm) -> np.ndarray:
        """(N,) wavelengths -> (N, C) channel response to a narrow band at each wavelength (linear
        interpolation of the curves, 0 outside them)."""
        wl = np.atleast_1d(np.asarray(wavelength_nm, dtype=np.float64))
        return np.stack([np.interp(wl, self.wavelength_nm, t, left=0.0, right=0.0) for t in self.transmission],
                        axis=1)

    def subset(self, channels: list[int]) -> FilterSet:
        """The set restricted to ``channels`` (indices, in the given order)."""
        return FilterSet(spec=self.spec, names=tuple(self.names[c] for c in channels),
                         wavelength_nm=self.wavelength_nm, transmission=self.transmission[channels], kind=self.kind,
                         record=self.record)

    def resampled(self, grid_nm: np.ndarray) -> FilterSet:
        """The same set tabulated on ``grid_nm`` (linear interpolation, 0 outside the curves)."""
        return FilterSet(spec=self.spec, names=self.names, wavelength_nm=grid_nm,
                         transmission=resample(self.transmission, self.wavelength_nm, grid_nm), kind=self.kind,
                         record=self.record)


def resample(values: np.ndarray, wavelength_nm: np.ndarray, grid_nm: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (..., N) given at ``wavelength_nm`` (N,) onto ``grid_nm`` (L,);
    zero outside. Returns (..., L) float64."""
    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(-1, values.shape[-1])
    out = np.stack([np.interp(grid_nm, wavelength_nm, row, left=0.0, right=0.0) for row in flat])
    return out.reshape(values.shape[:-1] + (len(grid_nm),))


# --- the band model --------------------------------------------------------------------------------

#: Band fields: (what is expected, check).
_BAND_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "name": ("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "centre_nm": ("a finite number", is_number),
    "fwhm_nm": (f"a width of {MIN_FWHM_NM:g}-{MAX_FWHM_NM:g} nm",
                lambda v: is_number(v) and MIN_FWHM_NM <= v <= MAX_FWHM_NM),
    "peak": ("a number in (0, 1]", lambda v: is_number(v) and 0 < v <= 1),
    "shape": (f"one of {list(SHAPE_ORDERS)}", lambda v: isinstance(v, str) and v in SHAPE_ORDERS),
}


def bandpass_transmission(wavelength_nm: np.ndarray, *, centre_nm: float, fwhm_nm: float, peak: float,
                          shape: str) -> np.ndarray:
    """Filter transmission (fraction 0-1) at ``wavelength_nm`` (any shape, nm); same shape.

    ``T = peak * exp(-ln2 * |2 (x - centre) / fwhm|^(2 m))`` with m = 1 ("gaussian") or
    m = 4 ("flat_top", super-Gaussian), so ``T(centre +- fwhm/2) = peak / 2`` for both.
    """
    for name, value in (("centre_nm", centre_nm), ("fwhm_nm", fwhm_nm), ("peak", peak), ("shape", shape)):
        expected, check = _BAND_FIELDS[name]
        if not check(value):
            raise ValueError(f"{name}: expected {expected}, got {value!r}")
    u = np.abs(2.0 * (np.asarray(wavelength_nm, dtype=float) - centre_nm) / fwhm_nm)
    return peak * np.exp(-math.log(2.0) * u ** (2 * SHAPE_ORDERS[shape]))


def parse_band_list(text: str, source: str) -> tuple[tuple[str, ...], np.ndarray]:
    """A TOML band list's text ([provenance] + [[band]] tables) -> (names, (C, 401) transmission on
    BAND_GRID_NM). Bands in file order, which must have increasing ``centre_nm`` and distinct names."""
    data = parse_toml(text, source)
    require_keys(source, "(top level)", data, ("provenance", "band"))
    check_provenance(data["provenance"], source)
    bands = data["band"]
    if not isinstance(bands, list) or not bands:
        raise DataFileError(source, "band", "a non-empty [[band]] array of tables", repr(bands))
    for i, band in enumerate(bands):
        require_keys(source, f"band[{i}]", band, tuple(_BAND_FIELDS))
        for name, (expected, check) in _BAND_FIELDS.items():
            if not check(band[name]):
                raise DataFileError(source, f"band[{i}].{name}", expected, repr(band[name]))
        if not BAND_GRID_NM[0] <= band["centre_nm"] <= BAND_GRID_NM[-1]:
            raise DataFileError(source, f"band[{i}].centre_nm",
                                f"a wavelength inside {BAND_GRID_NM[0]:g}-{BAND_GRID_NM[-1]:g} nm",
                                repr(band["centre_nm"]))
        if i and band["centre_nm"] <= bands[i - 1]["centre_nm"]:
            raise DataFileError(source, f"band[{i}].centre_nm",
                                f"more than band[{i - 1}].centre_nm = {bands[i - 1]['centre_nm']}", repr(band["centre_nm"]))
        if band["name"] in (b["name"] for b in bands[:i]):
            raise DataFileError(source, f"band[{i}].name", "a name not used by an earlier band", repr(band["name"]))
    curves = np.stack([bandpass_transmission(BAND_GRID_NM, **{k: v for k, v in b.items() if k != "name"})
                       for b in bands])
    return tuple(b["name"] for b in bands), curves


def equal_bands(n_bands: int, fwhm_nm: float | None = None) -> list[dict]:
    """N equally spaced ``[[band]]`` tables over EQUAL_BANDS_RANGE_NM, for filter ablations.

    MODELLED ASSUMPTION (not a real camera, as filters/equal*.toml): gaussian bands centred at
    420 + (k + 0.5) * 330 / N nm (k = 0..N-1); FWHM (nm) default 1.25 x the spacing, so neighbours
    overlap and every wavelength of the source is seen by two bands; peak transmission 0.9.
    """
    if not isinstance(n_bands, int) or n_bands < 1:
        raise ValueError(f"n_bands: expected an integer >= 1, got {n_bands!r}")
    lo, hi = EQUAL_BANDS_RANGE_NM
    spacing_nm = (hi - lo) / n_bands
    fwhm = 1.25 * spacing_nm if fwhm_nm is None else float(fwhm_nm)
    return [{"name": f"b{c:.0f}", "centre_nm": float(c), "fwhm_nm": fwhm, "peak": 0.9, "shape": "gaussian"}
            for c in lo + (np.arange(n_bands) + 0.5) * spacing_nm]


def band_list_toml(bands: list[dict], *, how: str) -> str:
    """A filter TOML file's text (``[provenance]`` + ``[[band]]`` list, ``parse_band_list``'s format)
    for project-modelled bands; ``how`` says what was assumed."""
    lines = ["[provenance]", 'source = "Project filter set for ablation studies (not a real camera)"',
             'units = "transmission, fraction 0-1"', 'licence = "CC0-1.0 (project-made model)"',
             'kind = "modelled"', f"how = {json.dumps(how)}", ""]  # a JSON string is a TOML basic string
    for b in bands:
        lines += ["[[band]]", f'name = "{b["name"]}"', f"centre_nm = {b['centre_nm']:.4f}",
                  f"fwhm_nm = {b['fwhm_nm']:.4f}", f"peak = {b['peak']}", f'shape = "{b["shape"]}"', ""]
    return "\n".join(lines)


def equal_bands_toml(spec: str) -> str:
    """``equal:N`` or ``equal:N:FWHM_NM`` -> the text of its filter TOML (``equal_bands``); a frame
    records this text, so the set is read back like any filter file."""
    parts = spec.split(":")[1:]
    try:
        if len(parts) not in (1, 2):
            raise ValueError
        n_bands = int(parts[0])
        fwhm_nm = float(parts[1]) if len(parts) == 2 else None
        if n_bands < 1 or n_bands > 64 or (fwhm_nm is not None and not 1.0 <= fwhm_nm <= 400.0):
            raise ValueError
    except ValueError:
        raise FilterError(f"camera: {spec!r}: expected equal:N or equal:N:FWHM_NM with N an integer 1-64 and "
                          f"FWHM 1-400 nm, e.g. equal:8 or equal:8:40") from None
    bands = equal_bands(n_bands, fwhm_nm)
    lo, hi = EQUAL_BANDS_RANGE_NM
    how = (f"MODELLED ASSUMPTION ({spec}): {n_bands} gaussian bands, centres at {lo:g} + (k + 0.5) * {hi - lo:g} / "
           f"{n_bands} nm, FWHM {bands[0]['fwhm_nm']:.4g} nm"
           f"{' (1.25 x the spacing)' if fwhm_nm is None else ''}, peak transmission 0.9")
    return band_list_toml(bands, how=how)


# --- reading a set ---------------------------------------------------------------------------------

def _parse(text: str, suffix: str, source: str) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(names, wavelength_nm, transmission (C, L)) of a filter file's text; suffix ".toml" or ".csv"."""
    if suffix == ".toml":
        names, curves = parse_band_list(text, source)
        return names, BAND_GRID_NM.copy(), curves
    if suffix == ".csv":
        table = parse_csv_table(text, source)
        return table.labels, table.wavelength_nm, table.values.T.copy()
    raise FilterError(f"{source}: filter file: expected a .toml band list or a .csv curve file")


def _checked(spec: str, names, wavelength_nm, transmission, kind: str, record: dict) -> FilterSet:
    bad = np.flatnonzero(~((transmission >= 0).all(axis=1) & (transmission <= 1).all(axis=1)))
    if len(bad):
        c = int(bad[0])
        raise FilterError(f"{spec}: channel {names[c]!r}: expected a response in [0, 1] (a transmission or a "
                          f"peak-normalised sensitivity), got {transmission[c].min():g}..{transmission[c].max():g}")
    dark = np.flatnonzero(~(transmission.max(axis=1) > 0))
    if len(dark):
        raise FilterError(f"{spec}: channel {names[int(dark[0])]!r}: expected a response > 0 somewhere")
    scaled = transmission / transmission.max(axis=1, keepdims=True)  # > 0 (checked): its norm is >= 1
    unit = scaled / np.linalg.norm(scaled, axis=1, keepdims=True)
    cosine = np.triu(unit @ unit.T, 1)
    if cosine.max(initial=0.0) > MAX_CHANNEL_COSINE:
        i, j = np.unravel_index(np.argmax(cosine), cosine.shape)
        angle = np.degrees(np.arccos(min(cosine[i, j], 1.0)))
        raise FilterError(f"{spec}: channels {names[i]!r} and {names[j]!r} respond alike (their curves are "
                          f"{angle:.2f} deg apart, cosine {cosine[i, j]:.5f} > {MAX_CHANNEL_COSINE}): no decoder "
                          f"can tell their colours apart")
    return FilterSet(spec=spec, names=tuple(names), wavelength_nm=wavelength_nm, transmission=transmission, kind=kind,
                     record=record)


def _builtin(name: str) -> FilterSet:
    file, kind = BUILTIN_FILTER_SETS[name]
    path = spectra_dir() / file
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FilterError(f"{path}: cannot read the shipped filter set {name!r} ({exc.strerror or exc})") from None
    names, wavelength, curves = _parse(text, path.suffix, str(path))
    if name == "rgb":
        missing = [c for c in RGB_CHANNELS if c not in names]
        if missing:
            raise FilterError(f"{path}: columns: expected red, green, blue, missing {missing}")
        curves, names = curves[[names.index(c) for c in RGB_CHANNELS]], RGB_CHANNELS
    return _checked(name, names, wavelength, curves, kind, {"spec": name})


def load_filter_set(spec: str) -> FilterSet:
    """"rgb", "ms8", "equal:N[:FWHM_NM]", or a path to a ``.toml`` band list / ``.csv`` curve file.

    Raises FilterError (or a DataFileError) naming the file (or the unknown name) and what was expected.
    """
    if not isinstance(spec, str):
        raise FilterError(f"camera: expected a filter set name or file, got {spec!r}")
    if spec in BUILTIN_FILTER_SETS:
        return _builtin(spec)
    if spec.startswith("equal:"):
        text = equal_bands_toml(spec)
        return _checked(spec, *_parse(text, ".toml", spec), "transmission",
                        {"spec": spec, "file_text": text, "file_suffix": ".toml"})
    path = Path(spec)
    if path.suffix not in (".toml", ".csv"):
        raise FilterError(f"camera: unknown filter set {spec!r}: expected one of {', '.join(BUILTIN_FILTER_SETS)}, "
                          f"equal:N[:FWHM_NM] or a filter file ending .toml or .csv")
    if not path.is_file():
        raise FilterError(f"{path}: filter file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FilterError(f"{path}: cannot read the filter file ({exc})") from None
    return _checked(spec, *_parse(text, path.suffix, str(path)), "transmission",
                    {"spec": spec, "file_text": text, "file_suffix": path.suffix})


def filter_set_from_record(record: Any, *, where: str = "frame.json: record.filter_set") -> FilterSet:
    """The filter set a frame records ({"spec"[, "file_text", "file_suffix"]}): a shipped set by name,
    otherwise read from the recorded text (no file needed; "file_suffix" defaults to the spec's)."""
    if not isinstance(record, dict) or not isinstance(record.get("spec"), str):
        raise FilterError(f"{where}.spec: missing (expected the filter set's name or file)")
    spec, text = record["spec"], record.get("file_text")
    if text is None or spec in BUILTIN_FILTER_SETS:
        return load_filter_set(spec)
    if not isinstance(text, str):
        raise FilterError(f"{where}.file_text: expected the filter file's text, got {type(text).__name__}")
    suffix = str(record.get("file_suffix", Path(spec).suffix))
    names, wavelength, curves = _parse(text, suffix, f"{where}.file_text ({spec})")
    return _checked(spec, names, wavelength, curves, "transmission",
                    {"spec": spec, "file_text": text, "file_suffix": suffix})
