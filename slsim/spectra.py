"""Load the spectral data shipped in ``spectra/``: glass dispersion, source, cameras.

Wavelengths are in nanometres everywhere except inside the Sellmeier formula
(micrometres, as the data sheet). Channel order = band order everywhere: channels
are ordered by increasing (peak or centre) wavelength, e.g. blue, green, red.

Every file carries provenance (``source``, ``units``, ``licence``, ``kind`` and,
for modelled data, ``how``); see ``spectra/README.md`` for the CSV convention.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import zip_longest
from pathlib import Path
from typing import Any

import colour
import numpy as np

SPECTRA_DIR: Path = Path(
    os.environ.get("SLSIM_SPECTRA_DIR", Path(__file__).resolve().parents[1] / "spectra")
)

SF11_FILE = "sf11_sellmeier.toml"
SUPERCONTINUUM_FILE = "supercontinuum.csv"
RGB_FILE = "rgb_nikon_d5100_npl.csv"
MS8_FILE = "ms8_filters.toml"
QE_ICX204_FILE = "qe_icx204_modelled.csv"  # read by slsim.sensor (cameras/*.toml name it)
HAEMOGLOBIN_FILE = "haemoglobin_prahl.csv"  # read by slsim.tissue
WHITE_LIGHT_FILE = "white_light_d65.csv"
DATA_FILES: tuple[str, ...] = (SF11_FILE, SUPERCONTINUUM_FILE, RGB_FILE, MS8_FILE, QE_ICX204_FILE, HAEMOGLOBIN_FILE,
                               WHITE_LIGHT_FILE)

PROVENANCE_KEYS = ("source", "units", "licence", "kind")
KINDS = ("measured", "modelled")
FILTER_GRID_NM = np.arange(380.0, 781.0)  # 1 nm grid of load_filter_set_toml
SHAPE_ORDERS = {"gaussian": 1, "flat_top": 4}  # super-Gaussian order m per shape


class SpectraFormatError(ValueError):
    """A data file does not follow the format; names the file, field, expected and got."""

    def __init__(self, path: str | Path, field: str, expected: str, got: object) -> None:
        self.path, self.field = Path(path), field
        super().__init__(f"{self.path.name}: {field}: expected {expected}, got {got}")


def _require_keys(path: Path, where: str, table: Any, keys: Sequence[str]) -> None:
    """Raise unless ``table`` is a dict holding exactly ``keys`` (no missing, no unknown)."""
    if not isinstance(table, dict):
        raise SpectraFormatError(path, where, "a table", repr(table))
    for key in table:  # unknown first, so a misspelling is reported under its own name
        if key not in keys:
            raise SpectraFormatError(path, f"{where}.{key}", f"only the fields {list(keys)}", f"unknown field {key!r}")
    for key in keys:
        if key not in table:
            raise SpectraFormatError(path, f"{where}.{key}", "a value", "nothing (missing)")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise SpectraFormatError(path, "(syntax)", "valid TOML", str(err)) from None


def _csv_header(path: Path) -> tuple[dict[str, str], int, list[str]]:
    """Split a CSV into its ``# key: value`` provenance, its line count, and the other lines."""
    lines = path.read_text(encoding="utf-8").splitlines()
    prov: dict[str, str] = {}
    n = 0
    while n < len(lines) and lines[n].startswith("#"):
        key, sep, value = lines[n][1:].partition(":")
        key = key.strip()
        if not sep or not key or key in prov:
            raise SpectraFormatError(path, f"line {n + 1}", "'# key: value' with a new key", repr(lines[n]))
        prov[key] = value.strip()
        n += 1
    return prov, n, lines[n:]


def read_provenance(path: str | Path) -> dict[str, str]:
    """Provenance of a data file: CSV ``# key: value`` lines or the TOML ``[provenance]`` table.

    Requires non-empty ``source``, ``units``, ``licence``, ``kind`` (measured | modelled),
    and ``how`` when kind is modelled.
    """
    path = Path(path)
    if path.suffix == ".csv":
        prov, _, _ = _csv_header(path)
    else:
        prov = _read_toml(path).get("provenance", {})
        if not isinstance(prov, dict):
            raise SpectraFormatError(path, "provenance", "a table", repr(prov))
    required = PROVENANCE_KEYS + (("how",) if prov.get("kind") == "modelled" else ())
    for key in required:
        value = prov.get(key)
        if not isinstance(value, str) or not value.strip():
            raise SpectraFormatError(path, f"provenance.{key}", "a non-empty string", repr(value))
    if prov["kind"] not in KINDS:
        raise SpectraFormatError(path, "provenance.kind", f"one of {list(KINDS)}", repr(prov["kind"]))
    return prov


@dataclass(frozen=True)
class Sellmeier:
    """Three-term Sellmeier dispersion ``n^2 = 1 + sum B_i L^2 / (L^2 - C_i)``, L in um."""

    B: tuple[float, float, float]
    C_um2: tuple[float, float, float]

    def n(self, wavelength_nm: np.ndarray) -> np.ndarray:
        """Refractive index at ``wavelength_nm`` (any shape, nm); same shape as the input."""
        lam2 = (np.asarray(wavelength_nm, dtype=float)[..., None] * 1e-3) ** 2
        return np.sqrt(1.0 + np.sum(np.asarray(self.B) * lam2 / (lam2 - np.asarray(self.C_um2)), axis=-1))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def load_sf11_sellmeier() -> Sellmeier:
    """Schott SF11 Sellmeier coefficients from ``spectra/sf11_sellmeier.toml``."""
    path = SPECTRA_DIR / SF11_FILE
    read_provenance(path)
    data = _read_toml(path)
    _require_keys(path, "(top level)", data, ("provenance", "sellmeier"))
    table = data["sellmeier"]
    _require_keys(path, "sellmeier", table, ("B", "C_um2", "n_d", "valid_range_nm"))
    for key in ("B", "C_um2"):
        value = table[key]
        if not (isinstance(value, list) and len(value) == 3 and all(_is_number(v) and v > 0 for v in value)):
            raise SpectraFormatError(path, f"sellmeier.{key}", "a list of 3 positive numbers", repr(value))
    return Sellmeier(B=tuple(map(float, table["B"])), C_um2=tuple(map(float, table["C_um2"])))


def _parse_number(path: Path, field: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise SpectraFormatError(path, field, "a finite number", repr(text))
    return value


def load_csv_spectra(path: str | Path, columns: Sequence[str] | None = None) -> colour.MultiSpectralDistributions:
    """Read a CSV following the ``spectra/`` convention into an (n_wavelengths, n_channels) MSDS.

    The first column must be ``wavelength_nm`` (strictly increasing, nm); the others are
    channels, labelled by their header. ``columns``, if given, is the exact header required.
    """
    path = Path(path)
    read_provenance(path)
    _, n_header, lines = _csv_header(path)
    first = n_header + 1  # line number of the column header
    header = [name.strip() for name in lines[0].split(",")] if lines else []
    expected = list(columns) if columns is not None else ["wavelength_nm", *header[1:]]
    for i, (want, got) in enumerate(zip_longest(expected, header), start=1):
        if want != got:
            raise SpectraFormatError(path, f"line {first}, column {i}", f"{want!r} (columns {expected})", repr(got))
    if len(header) < 2 or len(set(header)) != len(header):
        raise SpectraFormatError(path, f"line {first} (columns)", "at least 2 unique column names", header)
    rows = []
    for number, line in enumerate(lines[1:], start=first + 1):
        fields = [field.strip() for field in line.split(",")]
        if len(fields) != len(header):
            raise SpectraFormatError(path, f"line {number}", f"{len(header)} comma-separated values", len(fields))
        rows.append([_parse_number(path, f"line {number}, column {col}", field)
                     for col, field in zip(header, fields, strict=True)])
    data = np.array(rows).reshape(-1, len(header))
    if len(data) < 2:
        raise SpectraFormatError(path, "data rows", "at least 2", len(data))
    steps = np.diff(data[:, 0])
    if np.any(steps <= 0):
        bad = int(np.argmax(steps <= 0)) + 1
        raise SpectraFormatError(
            path, f"line {first + 1 + bad}, column wavelength_nm", "strictly increasing wavelengths",
            f"{data[bad, 0]:g} after {data[bad - 1, 0]:g}",
        )
    return colour.MultiSpectralDistributions(data[:, 1:], data[:, 0], labels=header[1:], name=path.stem)


def load_supercontinuum() -> colour.SpectralDistribution:
    """Relative spectral power density of the supercontinuum source, 400-780 nm, max 1 (modelled)."""
    msds = load_csv_spectra(SPECTRA_DIR / SUPERCONTINUUM_FILE, columns=("wavelength_nm", "relative_power"))
    return colour.SpectralDistribution(msds.values[:, 0], msds.wavelengths, name=msds.name)


def load_white_light() -> colour.SpectralDistribution:
    """Relative spectral power density of the endoscope's white light, 380-780 nm (D65, modelled)."""
    msds = load_csv_spectra(SPECTRA_DIR / WHITE_LIGHT_FILE, columns=("wavelength_nm", "relative_power"))
    return colour.SpectralDistribution(msds.values[:, 0], msds.wavelengths, name=msds.name)


def load_rgb_sensitivities() -> colour.MultiSpectralDistributions:
    """RGB camera sensitivities, 380-780 nm at 5 nm, peak 1, channels ordered blue, green, red."""
    msds = load_csv_spectra(SPECTRA_DIR / RGB_FILE, columns=("wavelength_nm", "red", "green", "blue"))
    order = ("blue", "green", "red")
    values = np.stack([msds.signals[label].values for label in order], axis=-1)
    return colour.MultiSpectralDistributions(values, msds.wavelengths, labels=order, name=msds.name)


# Band fields: (what is expected, check).
_BAND_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "name": ("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "centre_nm": ("a finite number", _is_number),
    "fwhm_nm": ("a positive number", lambda v: _is_number(v) and v > 0),
    "peak": ("a number in (0, 1]", lambda v: _is_number(v) and 0 < v <= 1),
    "shape": (f"one of {list(SHAPE_ORDERS)}", lambda v: isinstance(v, str) and v in SHAPE_ORDERS),
}


def bandpass_transmission(
    wavelength_nm: np.ndarray, *, centre_nm: float, fwhm_nm: float, peak: float, shape: str
) -> np.ndarray:
    """Filter transmission (fraction 0-1) at ``wavelength_nm`` (any shape, nm); same shape.

    ``T = peak * exp(-ln2 * |2 (x - centre) / fwhm|^(2 m))`` with m = 1 ("gaussian") or
    m = 4 ("flat_top", super-Gaussian), so ``T(centre +- fwhm/2) = peak / 2`` for both.
    """
    for field, value in (("centre_nm", centre_nm), ("fwhm_nm", fwhm_nm), ("peak", peak), ("shape", shape)):
        expected, check = _BAND_FIELDS[field]
        if not check(value):
            raise ValueError(f"{field}: expected {expected}, got {value!r}")
    u = np.abs(2.0 * (np.asarray(wavelength_nm, dtype=float) - centre_nm) / fwhm_nm)
    return peak * np.exp(-math.log(2.0) * u ** (2 * SHAPE_ORDERS[shape]))


def load_filter_set_toml(path: str | Path) -> colour.MultiSpectralDistributions:
    """Filter set from a TOML ``[[band]]`` list as an MSDS on the 1 nm grid 380-780 nm.

    Shape (401, n_bands); channels in file order, which must have increasing ``centre_nm``.
    """
    path = Path(path)
    read_provenance(path)
    data = _read_toml(path)
    _require_keys(path, "(top level)", data, ("provenance", "band"))
    bands = data["band"]
    if not isinstance(bands, list) or not bands:
        raise SpectraFormatError(path, "band", "a non-empty [[band]] array of tables", repr(bands))
    for i, band in enumerate(bands):
        _require_keys(path, f"band[{i}]", band, tuple(_BAND_FIELDS))
        for field, (expected, check) in _BAND_FIELDS.items():
            if not check(band[field]):
                raise SpectraFormatError(path, f"band[{i}].{field}", expected, repr(band[field]))
        if not FILTER_GRID_NM[0] <= band["centre_nm"] <= FILTER_GRID_NM[-1]:
            raise SpectraFormatError(path, f"band[{i}].centre_nm",
                                     f"a wavelength inside the rendered range {FILTER_GRID_NM[0]:g}-"
                                     f"{FILTER_GRID_NM[-1]:g} nm", repr(band["centre_nm"]))
        if i and band["centre_nm"] <= bands[i - 1]["centre_nm"]:
            raise SpectraFormatError(
                path, f"band[{i}].centre_nm", f"more than band[{i - 1}].centre_nm = {bands[i - 1]['centre_nm']}",
                repr(band["centre_nm"]),
            )
        if band["name"] in (b["name"] for b in bands[:i]):
            raise SpectraFormatError(path, f"band[{i}].name", "a name not used by an earlier band", repr(band["name"]))
    values = np.stack(
        [bandpass_transmission(FILTER_GRID_NM, **{k: v for k, v in b.items() if k != "name"}) for b in bands], axis=-1
    )
    return colour.MultiSpectralDistributions(values, FILTER_GRID_NM, labels=[b["name"] for b in bands], name=path.stem)


#: The source's band (paper: 420-750 nm supercontinuum), over which equal_bands spreads its bands.
EQUAL_BANDS_RANGE_NM = (420.0, 750.0)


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
    """A filter TOML file's text (``[provenance]`` + ``[[band]]`` list, load_filter_set_toml's format)
    for project-modelled bands; ``how`` says what was assumed."""
    lines = ["[provenance]", 'source = "Project filter set for ablation studies (not a real camera)"',
             'units = "transmission, fraction 0-1"', 'licence = "CC0-1.0 (project-made model)"',
             'kind = "modelled"', f"how = {json.dumps(how)}", ""]  # a JSON string is a TOML basic string
    for b in bands:
        lines += ["[[band]]", f'name = "{b["name"]}"', f"centre_nm = {b['centre_nm']:.4f}",
                  f"fwhm_nm = {b['fwhm_nm']:.4f}", f"peak = {b['peak']}", f'shape = "{b["shape"]}"', ""]
    return "\n".join(lines)


def load_ms8_filters() -> colour.MultiSpectralDistributions:
    """The shipped 8-band filter-wheel camera (modelled), shape (401, 8) on 380-780 nm."""
    return load_filter_set_toml(SPECTRA_DIR / MS8_FILE)
