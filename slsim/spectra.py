"""The physical data shipped in ``spectra/``: glass dispersion, the source, the white light.

Wavelengths are in nanometres everywhere except inside the Sellmeier formula (micrometres, as the
data sheet). Every file carries provenance (``source``, ``units``, ``licence``, ``kind`` and, for
modelled data, ``how``); the file convention and its readers are ``slio.datafile``, the camera
filter sets ``slio.filters``. Other modules read their own tables through ``load_table``:
haemoglobin (slsim.tissue) and the sensor's QE (slsim.sensor).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slio.datafile import DataFileError, SpectralTable, is_number, load_csv_table, parse_toml, read_provenance, \
    require_keys, spectra_dir

__all__ = ["SPECTRA_DIR", "DATA_FILES", "Sellmeier", "load_sf11_sellmeier", "load_supercontinuum", "load_white_light",
           "load_table"]

SPECTRA_DIR: Path = spectra_dir()

SF11_FILE = "sf11_sellmeier.toml"
SUPERCONTINUUM_FILE = "supercontinuum.csv"
RGB_FILE = "rgb_nikon_d5100_npl.csv"          # read by slio.filters ("rgb")
MS8_FILE = "ms8_filters.toml"                 # read by slio.filters ("ms8")
QE_ICX204_FILE = "qe_icx204_modelled.csv"     # read by slsim.sensor (cameras/*.toml name it)
HAEMOGLOBIN_FILE = "haemoglobin_prahl.csv"    # read by slsim.tissue
WHITE_LIGHT_FILE = "white_light_d65.csv"
SRGB_FILE = "srgb_of_wavelength.csv"          # read by slsim.preview
DATA_FILES: tuple[str, ...] = (SF11_FILE, SUPERCONTINUUM_FILE, RGB_FILE, MS8_FILE, QE_ICX204_FILE, HAEMOGLOBIN_FILE,
                               WHITE_LIGHT_FILE, SRGB_FILE)


@dataclass(frozen=True)
class Sellmeier:
    """Three-term Sellmeier dispersion ``n^2 = 1 + sum B_i L^2 / (L^2 - C_i)``, L in um."""

    B: tuple[float, float, float]
    C_um2: tuple[float, float, float]

    def n(self, wavelength_nm: np.ndarray) -> np.ndarray:
        """Refractive index at ``wavelength_nm`` (any shape, nm); same shape as the input."""
        lam2 = (np.asarray(wavelength_nm, dtype=float)[..., None] * 1e-3) ** 2
        return np.sqrt(1.0 + np.sum(np.asarray(self.B) * lam2 / (lam2 - np.asarray(self.C_um2)), axis=-1))


def load_sf11_sellmeier() -> Sellmeier:
    """Schott SF11 Sellmeier coefficients from ``spectra/sf11_sellmeier.toml``."""
    path = SPECTRA_DIR / SF11_FILE
    read_provenance(path)
    data = parse_toml(path.read_text(encoding="utf-8"), str(path))
    require_keys(str(path), "(top level)", data, ("provenance", "sellmeier"))
    table = data["sellmeier"]
    require_keys(str(path), "sellmeier", table, ("B", "C_um2", "n_d", "valid_range_nm"))
    for key in ("B", "C_um2"):
        value = table[key]
        if not (isinstance(value, list) and len(value) == 3 and all(is_number(v) and v > 0 for v in value)):
            raise DataFileError(path, f"sellmeier.{key}", "a list of 3 positive numbers", repr(value))
    return Sellmeier(B=tuple(map(float, table["B"])), C_um2=tuple(map(float, table["C_um2"])))


def load_table(name: str, columns: tuple[str, ...]) -> SpectralTable:
    """The CSV data file ``spectra/<name>`` with exactly ``columns`` (the first: wavelength_nm)."""
    return load_csv_table(SPECTRA_DIR / name, columns=columns)


def load_supercontinuum() -> SpectralTable:
    """Relative spectral power density of the supercontinuum source, 400-780 nm, max 1 (modelled):
    column ``relative_power``."""
    return load_table(SUPERCONTINUUM_FILE, ("wavelength_nm", "relative_power"))


def load_white_light() -> SpectralTable:
    """Relative spectral power density of the endoscope's white light, 380-780 nm (D65, modelled):
    column ``relative_power``."""
    return load_table(WHITE_LIGHT_FILE, ("wavelength_nm", "relative_power"))
