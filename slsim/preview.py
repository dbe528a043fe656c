"""Pictures of frames: a false-colour preview of any number of channels, with truth labels on top.

Each channel is shown in the sRGB colour of its peak wavelength (so an RGB camera looks natural and
an 8-band stack looks like the spectrum it samples); the sum is white-balanced, scaled to the
99.9th percentile and sRGB-encoded. The colour of a wavelength is read from
``spectra/srgb_of_wavelength.csv`` (CIE 1931 observer, sRGB primaries, on the 0.1 nm grid; see its
header), so that writing a preview needs neither colour-science nor matplotlib.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from slsim import spectra


@lru_cache(maxsize=1)
def wavelength_colours() -> tuple[np.ndarray, np.ndarray]:
    """(wavelength_nm (L,), linear sRGB (L, 3)) of spectra/srgb_of_wavelength.csv, read once."""
    table = spectra.load_table(spectra.SRGB_FILE, ("wavelength_nm", "red", "green", "blue"))
    return table.wavelength_nm, table.values


def channel_colours(peak_wavelength_nm: np.ndarray) -> np.ndarray:
    """(C,) peak wavelengths, nm -> (C, 3) linear sRGB colours (gamut-clipped, max component 1):
    the table's row at a grid wavelength, linear between rows elsewhere."""
    wavelength_nm, rgb_table = wavelength_colours()
    peaks = np.asarray(peak_wavelength_nm, dtype=np.float64)
    rgb = np.stack([np.interp(peaks, wavelength_nm, rgb_table[:, k]) for k in range(3)], axis=-1)
    return rgb / np.maximum(rgb.max(axis=1, keepdims=True), 1e-12)


@lru_cache(maxsize=1)
def srgb_thresholds() -> np.ndarray:
    """(255,) float64: the linear value at which the 8-bit sRGB code reaches k = 1..255, i.e. where the
    transfer function (IEC 61966-2-1) reaches (k - 1/2) / 255: its inverse there, y / 12.92 below
    y = 0.04045, ((y + 0.055) / 1.055)^2.4 above."""
    y = (np.arange(1, 256) - 0.5) / 255
    return np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)


def srgb_levels(linear: np.ndarray) -> np.ndarray:
    """8-bit sRGB codes of linear values in [0, 1]: round(255 srgb(x)), as the count of
    ``srgb_thresholds`` at or below x (a table lookup, not a power per pixel)."""
    return np.searchsorted(srgb_thresholds(), linear, side="right").astype(np.uint8)


def false_colour(image: np.ndarray, peak_wavelength_nm: np.ndarray) -> np.ndarray:
    """(H, W, C) linear image -> (H, W, 3) uint8 sRGB picture."""
    colours = channel_colours(peak_wavelength_nm)
    colours = colours / np.maximum(colours.sum(axis=0, keepdims=True), 1e-12)  # white balance
    rgb = np.tensordot(np.asarray(image, dtype=np.float64), colours, axes=([2], [0]))
    scale = np.percentile(rgb, 99.9)
    rgb = np.clip(rgb / (scale if scale > 0 else 1.0), 0.0, 1.0)
    return srgb_levels(rgb)


def draw_labels(picture: np.ndarray, uv_px: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Copy of an (H, W, 3) uint8 picture with each label (N,) written at its (N, 2) position."""
    out = np.ascontiguousarray(picture.copy())
    scale = max(0.3, picture.shape[1] / 2400)
    for (u, v), text in zip(uv_px, labels, strict=True):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        centre = (int(round(u)), int(round(v)))
        cv2.drawMarker(out, centre, (255, 255, 0), cv2.MARKER_CROSS, max(3, int(8 * scale)), 1)
        cv2.putText(out, str(text), (centre[0] + 3, centre[1] - 3), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_png(path: str | Path, picture: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB picture as PNG."""
    if not cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write PNG")
