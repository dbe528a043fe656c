"""Wavelength from colour: the paper's "lookup table of filter transmission ratios" (Section 2.3, Fig. 3).

A narrowband spot of wavelength lambda seen through C filters T_c(lambda) has the channel vector
(T_1(lambda), ..., T_C(lambda)); its colour vector (unit vector, Section 2.2) depends on lambda
only through the *ratios* of the transmissions. The table holds that normalised response vector
on a fine wavelength grid; a measured colour vector is decoded to the wavelength whose table
vector has the smallest spectral angle (eq. 1) to it.

How well a wavelength can be told apart from its neighbours depends on how fast the normalised
response turns with wavelength (``angular_speed_rad_per_nm``): where only one filter responds (the
blue end of an RGB camera) the vector hardly moves and the estimate is uncertain; where several
filters overlap (8 bands) it turns quickly. ``estimate`` returns that uncertainty, see its
docstring for the definition.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from slrecon.preprocess import colour_vectors

__all__ = ["WavelengthLUT"]


@dataclass(frozen=True, eq=False)
class WavelengthLUT:
    """Normalised filter-response vectors over wavelength.

    wavelength_nm : (M,) float64, uniform grid, nm (entries where no channel responds are left out,
        so the grid may have gaps at its ends only if the filters stop responding there).
    vectors : (M, C) float64, unit response vector (T_1, ..., T_C) / |T| at each wavelength.
    step_nm : grid spacing, nm.
    angle_noise_rad : default angular uncertainty of a measured colour vector (see ``estimate``).
    """

    wavelength_nm: np.ndarray
    vectors: np.ndarray
    step_nm: float
    angle_noise_rad: float = 0.01

    @classmethod
    def from_filter_set(cls, transmission, wavelength_nm, *, range_nm: tuple[float, float] = (420.0, 750.0),
                        step_nm: float = 0.1, angle_noise_rad: float = 0.01) -> WavelengthLUT:
        """Build the table from filter curves.

        transmission : (C, L) relative response of each channel (any scale; only ratios matter), at
            ``wavelength_nm`` (L,) increasing, nm (e.g. ``slsim.filters.load_filter_set("ms8")``'s
            ``transmission`` with ``slsim.grid.WAVELENGTH_GRID_NM``). Linear interpolation between
            samples, zero outside them.
        range_nm : (min, max) wavelengths to tabulate, nm; the probe's source spans 420-750 nm.
        step_nm : table spacing, nm (0.1 nm: 3301 entries over 420-750 nm).
        angle_noise_rad : default angular noise of measured colour vectors, radians.
        """
        t = np.asarray(transmission, dtype=np.float64)
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        if t.ndim != 2 or wl.ndim != 1 or t.shape[1] != wl.size:
            raise ValueError(f"WavelengthLUT.from_filter_set: expected transmission (C, L) and "
                             f"wavelength_nm (L,), got {t.shape} and {wl.shape}")
        if wl.size < 2 or np.any(np.diff(wl) <= 0):
            raise ValueError("WavelengthLUT.from_filter_set: wavelength_nm must be increasing, >= 2 samples")
        if not np.all(np.isfinite(t)) or np.any(t < 0):
            raise ValueError("WavelengthLUT.from_filter_set: transmission must be finite and >= 0")
        lo, hi = map(float, range_nm)
        if not (hi > lo and step_nm > 0):
            raise ValueError(f"WavelengthLUT.from_filter_set: need range_nm (min < max) and step_nm > 0, "
                             f"got {range_nm}, {step_nm}")
        grid = lo + step_nm * np.arange(int(np.floor((hi - lo) / step_nm + 1e-9)) + 1)
        table = np.stack([np.interp(grid, wl, row, left=0.0, right=0.0) for row in t], axis=1)
        norm = np.linalg.norm(table, axis=1)
        keep = norm > 1e-9 * max(norm.max(), 1e-300)  # no channel responds -> wavelength undecodable
        if keep.sum() < 2:
            raise ValueError(f"WavelengthLUT.from_filter_set: the filters do not respond over {range_nm} nm")
        return cls(wavelength_nm=grid[keep], vectors=table[keep] / norm[keep, None], step_nm=float(step_nm),
                   angle_noise_rad=float(angle_noise_rad))

    @property
    def n_channels(self) -> int:
        return self.vectors.shape[1]

    def response(self, wavelength_nm) -> np.ndarray:
        """(N,) wavelengths, nm -> (N, C) unit response vectors (linear interpolation in the table)."""
        wl = np.atleast_1d(np.asarray(wavelength_nm, dtype=np.float64))
        v = np.stack([np.interp(wl, self.wavelength_nm, col) for col in self.vectors.T], axis=-1)
        return colour_vectors(v)

    @property
    def angular_speed_rad_per_nm(self) -> np.ndarray:
        """(M,) |d v / d lambda|: how fast the unit response vector turns, radians per nm.

        A colour-vector error of d theta radians moves the estimate by about d theta / speed nm.
        """
        return np.linalg.norm(np.gradient(self.vectors, self.wavelength_nm, axis=0), axis=1)

    def estimate(self, colour_vectors_, *, angle_noise_rad: float | None = None,
                 chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Decode colour vectors to wavelengths.

        colour_vectors_ : (N, C) (or (C,)) channel vectors; unit length is not required (they are
            normalised here), so a spot's summed radiance can be passed directly.
        Returns (wavelength_nm (N,), uncertainty_nm (N,)), float64, nm (scalars for a (C,) input).

        wavelength: the table wavelength with the smallest spectral angle theta_min to the input,
        refined between table entries by a parabola through the cosines at the best entry and its
        two neighbours (cos theta is quadratic in lambda near the minimum).

        uncertainty (definition): the input's angular uncertainty is
        sigma = hypot(angle_noise_rad, theta_min), the noise floor combined with the misfit (an
        input that is off the table's curve, e.g. a spot contaminated by a neighbour's light, is
        less certain). Every table wavelength whose angle to the input is <= theta_min + sigma is
        consistent with it; the uncertainty is half the span (max - min) of those wavelengths.
        Near a single, well-curved minimum this is ~ sigma / angular speed (the curvature); when a
        second local minimum lies within sigma of the best one (an ambiguous colour) the span
        covers both, so the uncertainty becomes half their separation; it is limited by the
        table's range. Zero or non-finite inputs give NaN for both, with a warning.
        """
        x = np.asarray(colour_vectors_, dtype=np.float64)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if x.ndim != 2 or x.shape[1] != self.n_channels:
            raise ValueError(f"WavelengthLUT.estimate: expected (N, {self.n_channels}) colour vectors, "
                             f"got shape {np.shape(colour_vectors_)}")
        noise = self.angle_noise_rad if angle_noise_rad is None else float(angle_noise_rad)
        finite = np.all(np.isfinite(x), axis=1)
        u = colour_vectors(np.where(finite[:, None], x, 0.0))
        valid = np.any(u != 0, axis=1)
        if not valid.all():
            warnings.warn(f"WavelengthLUT.estimate: {int((~valid).sum())} zero or non-finite colour vectors "
                          f"-> NaN", RuntimeWarning, stacklevel=2)
        wl = np.full(len(u), np.nan)
        unc = np.full(len(u), np.nan)
        grid, m = self.wavelength_nm, len(self.wavelength_nm)
        rows = np.flatnonzero(valid)
        for start in range(0, rows.size, chunk):
            idx = rows[start:start + chunk]
            # (n, M) cosines, meant clipped to [-1, 1] (rounding can put a product of unit vectors
            # just outside); only the rows whose maximum is past 1 (or <= -1) are clipped whole
            # (their argmax is then the first entry at the bound), the rest where it is used
            cos = u[idx] @ self.vectors.T
            n = np.arange(idx.size)
            j = np.argmax(cos, axis=1)
            over = (cos[n, j] > 1.0) | (cos[n, j] <= -1.0)
            if over.any():
                cos[over] = np.clip(cos[over], -1.0, 1.0)
                j[over] = np.argmax(cos[over], axis=1)
            c0, cm, cp = (np.clip(cos[n, k], -1.0, 1.0) for k in (j, np.maximum(j - 1, 0), np.minimum(j + 1, m - 1)))
            curv = cm - 2.0 * c0 + cp
            inner = (j > 0) & (j < m - 1) & (curv < 0)
            with np.errstate(invalid="ignore", divide="ignore"):
                delta = np.where(inner, 0.5 * (cm - cp) / np.where(inner, curv, 1.0), 0.0)
            wl[idx] = grid[j] + np.clip(delta, -0.5, 0.5) * self.step_nm
            theta_min = np.arccos(c0)
            sigma = np.hypot(noise, theta_min)
            level = np.cos(np.minimum(theta_min + sigma, np.pi))
            inside = cos >= level[:, None]  # = clip(cos) >= level, but where level is -1: every entry
            inside[level <= -1.0] = True
            first = np.argmax(inside, axis=1)
            last = m - 1 - np.argmax(inside[:, ::-1], axis=1)
            unc[idx] = 0.5 * (grid[last] - grid[first])
        if single:
            return wl[0], unc[0]
        return wl, unc
