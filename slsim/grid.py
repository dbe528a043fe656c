"""The common wavelength grid on which every spectrum of the simulator is tabulated.

Fibre bands are 1-9 nm wide, so 0.1 nm steps resolve each band with >= 10 samples; 380-780 nm covers
the source (420-750 nm) and every shipped filter curve. Between grid points spectra are linear.
"""
from __future__ import annotations

import numpy as np

from slio.filters import FilterError, FilterSet
from slio.filters import resample as _resample_rows

WAVELENGTH_MIN_NM = 380.0
WAVELENGTH_MAX_NM = 780.0
WAVELENGTH_STEP_NM = 0.1
#: (L,) float64, nm: the grid itself.
WAVELENGTH_GRID_NM = np.round(
    np.arange(WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM + WAVELENGTH_STEP_NM / 2, WAVELENGTH_STEP_NM), 6)
#: number of intervals between grid points (L - 1): the bins of tabulated sampling densities
WAVELENGTH_BINS = WAVELENGTH_GRID_NM.size - 1


def resample(wavelength_nm: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (..., N) given at ``wavelength_nm`` (N,) onto the grid; zero outside."""
    return _resample_rows(values, wavelength_nm, WAVELENGTH_GRID_NM)


def on_grid(filter_set: FilterSet) -> FilterSet:
    """``filter_set`` tabulated on the grid, as the renderer and the sensor model take it (itself when it
    already is). Every channel must peak inside the rendered range."""
    if filter_set.wavelength_nm is WAVELENGTH_GRID_NM:
        return filter_set
    for name, peak_nm in zip(filter_set.names, filter_set.peak_wavelength_nm, strict=True):
        if not WAVELENGTH_MIN_NM <= peak_nm <= WAVELENGTH_MAX_NM:
            raise FilterError(f"{filter_set.spec}: channel {name!r}: peaks at {peak_nm:g} nm, outside the rendered "
                              f"range {WAVELENGTH_MIN_NM:g}-{WAVELENGTH_MAX_NM:g} nm")
    return filter_set.resampled(WAVELENGTH_GRID_NM)


def integrate(values_on_grid: np.ndarray) -> np.ndarray:
    """Trapezoidal integral over wavelength (nm) of (..., L) grid-tabulated values."""
    return np.trapezoid(values_on_grid, dx=WAVELENGTH_STEP_NM, axis=-1)
