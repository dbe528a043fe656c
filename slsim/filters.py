"""Camera filter sets: the spectral response of each output channel, in band order.

A filter set is what a filter-ablation study varies: the RGB Bayer camera ("rgb"), the 8-band
filter-wheel camera ("ms8"), N equally spaced modelled bands ("equal:N" or "equal:N:FWHM_NM",
``slsim.spectra.equal_bands``), or any user set from a TOML band list (see spectra/README.md)
or a CSV of curves (first column wavelength_nm, one column per channel, provenance header).
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import colour
import numpy as np

from slsim import spectra
from slsim.config import ConfigError
from slsim.grid import WAVELENGTH_GRID_NM, resample

BUILTIN_FILTER_SETS = {"rgb": spectra.load_rgb_sensitivities, "ms8": spectra.load_ms8_filters}
SENSITIVITY_SETS = ("rgb",)  # whole-camera spectral sensitivities (QE included)


@dataclass(frozen=True, eq=False)
class FilterSet:
    """Channel responses on the common grid.

    ``transmission`` : (C, L) float64, relative response of each channel (0..1) on WAVELENGTH_GRID_NM.
    ``names`` : C channel names, in band order (increasing peak wavelength for the shipped sets).
    ``spec`` : how it was specified ("rgb", "ms8" or a file path), recorded in each frame.
    ``response`` : "transmission" (filters in front of a bare sensor, whose QE the sensor model
    adds) or "sensitivity" (whole-camera curves that include the silicon's QE, as "rgb").
    """

    spec: str
    names: tuple[str, ...]
    transmission: np.ndarray
    response: str = "transmission"

    @property
    def n_channels(self) -> int:
        return len(self.names)

    @property
    def peak_wavelength_nm(self) -> np.ndarray:
        """(C,) wavelength of each channel's maximum response, nm."""
        return WAVELENGTH_GRID_NM[np.argmax(self.transmission, axis=1)]

    def subset(self, channels: list[int]) -> FilterSet:
        """The set restricted to ``channels`` (indices, in the given order)."""
        return FilterSet(spec=self.spec, names=tuple(self.names[c] for c in channels),
                         transmission=self.transmission[channels], response=self.response)

    def to_msds(self) -> colour.MultiSpectralDistributions:
        """The set as colour-science MultiSpectralDistributions (for plotting or colorimetry)."""
        return colour.MultiSpectralDistributions(self.transmission.T, WAVELENGTH_GRID_NM,
                                                 labels=list(self.names), name=self.spec)


def equal_bands_toml(spec: str) -> str:
    """``equal:N`` or ``equal:N:FWHM_NM`` -> the text of its filter TOML (slsim.spectra.equal_bands);
    a frame records this text, so slrecon reads the set like any filter file."""
    parts = spec.split(":")[1:]
    try:
        if len(parts) not in (1, 2):
            raise ValueError
        n_bands = int(parts[0])
        fwhm_nm = float(parts[1]) if len(parts) == 2 else None
        if n_bands < 1 or n_bands > 64 or (fwhm_nm is not None and not 1.0 <= fwhm_nm <= 400.0):
            raise ValueError
    except ValueError:
        raise ConfigError(f"camera: {spec!r}: expected equal:N or equal:N:FWHM_NM with N an integer 1-64 and "
                          f"FWHM 1-400 nm, e.g. equal:8 or equal:8:40") from None
    bands = spectra.equal_bands(n_bands, fwhm_nm)
    lo, hi = spectra.EQUAL_BANDS_RANGE_NM
    how = (f"MODELLED ASSUMPTION ({spec}): {n_bands} gaussian bands, centres at {lo:g} + (k + 0.5) * {hi - lo:g} / "
           f"{n_bands} nm, FWHM {bands[0]['fwhm_nm']:.4g} nm"
           f"{' (1.25 x the spacing)' if fwhm_nm is None else ''}, peak transmission 0.9")
    return spectra.band_list_toml(bands, how=how)


def filter_record(spec: str) -> dict:
    """What a frame records of its filter set (and what identifies it, e.g. in slbench's cache key):
    {"spec"} for a shipped set; else also the file's text ("file_text") and its suffix ("file_suffix"),
    so the frame can be decoded (slrecon) and rerendered without the file; "equal:N" sets record their TOML."""
    if spec in BUILTIN_FILTER_SETS:
        return {"spec": spec}
    if spec.startswith("equal:"):
        return {"spec": spec, "file_text": equal_bands_toml(spec), "file_suffix": ".toml"}
    return {"spec": spec, "file_text": Path(spec).read_text(), "file_suffix": Path(spec).suffix}


def load_filter_set(spec: str) -> FilterSet:
    """"rgb", "ms8", "equal:N[:FWHM_NM]", or a path to a ``.toml`` band list / ``.csv`` curve file -> FilterSet.

    Raises ConfigError naming the file (or the unknown name) and what was expected.
    """
    if spec in BUILTIN_FILTER_SETS:
        msds = BUILTIN_FILTER_SETS[spec]()
    elif spec.startswith("equal:"):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "filters.toml"
            path.write_text(equal_bands_toml(spec))
            msds = spectra.load_filter_set_toml(path)
    else:
        path = Path(spec)
        if path.suffix not in (".toml", ".csv"):
            raise ConfigError(f"camera: unknown camera {spec!r}: expected one of {', '.join(BUILTIN_FILTER_SETS)}, "
                              f"equal:N[:FWHM_NM] or a filter file ending .toml or .csv")
        if not path.is_file():
            raise ConfigError(f"{path}: filter file not found")
        try:
            msds = (spectra.load_filter_set_toml(path) if path.suffix == ".toml"
                    else spectra.load_csv_spectra(path))
        except spectra.SpectraFormatError as exc:
            raise ConfigError(str(exc)) from exc
    wavelengths, values = np.asarray(msds.wavelengths), np.asarray(msds.values).T
    for name, curve in zip(msds.labels, values, strict=True):
        peak_nm = wavelengths[np.argmax(curve)]
        if not WAVELENGTH_GRID_NM[0] <= peak_nm <= WAVELENGTH_GRID_NM[-1]:
            raise ConfigError(f"{spec}: channel {name!r}: peaks at {peak_nm:g} nm, outside the rendered range "
                              f"{WAVELENGTH_GRID_NM[0]:g}-{WAVELENGTH_GRID_NM[-1]:g} nm")
    transmission = resample(wavelengths, values)
    if np.any(transmission < 0) or not np.all(transmission.max(axis=1) > 0):
        raise ConfigError(f"{spec}: every channel needs a non-negative response that is > 0 somewhere")
    return FilterSet(spec=spec, names=tuple(msds.labels), transmission=transmission,
                     response="sensitivity" if spec in SENSITIVITY_SETS else "transmission")
