"""The common wavelength grid on which every spectrum of the simulator is tabulated.

Fibre bands are 1-9 nm wide, so 0.1 nm steps resolve each band with >= 10 samples; 380-780 nm covers
the source (420-750 nm) and every shipped filter curve. Between grid points spectra are linear.
"""
from __future__ import annotations

import numpy as np

WAVELENGTH_MIN_NM = 380.0
WAVELENGTH_MAX_NM = 780.0
WAVELENGTH_STEP_NM = 0.1
#: (L,) float64, nm: the grid itself.
WAVELENGTH_GRID_NM = np.round(
    np.arange(WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM + WAVELENGTH_STEP_NM / 2, WAVELENGTH_STEP_NM), 6)


def resample(wavelength_nm: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (..., N) given at ``wavelength_nm`` (N,) onto the grid; zero outside."""
    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(-1, values.shape[-1])
    out = np.stack([np.interp(WAVELENGTH_GRID_NM, wavelength_nm, row, left=0.0, right=0.0) for row in flat])
    return out.reshape(values.shape[:-1] + (WAVELENGTH_GRID_NM.size,))


def integrate(values_on_grid: np.ndarray) -> np.ndarray:
    """Trapezoidal integral over wavelength (nm) of (..., L) grid-tabulated values."""
    return np.trapezoid(values_on_grid, dx=WAVELENGTH_STEP_NM, axis=-1)
