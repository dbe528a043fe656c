"""Synthetic spot images with known truth, for tests and benchmarks of the decoder.

Not a physical model (that is slsim's job): spots are radially symmetric profiles of known centre,
colour and brightness on a flat background, optionally with Gaussian noise, and optionally with a
halo: an exponential tail of the spot's colour, the look of subsurface scattering in tissue (its
length may differ per spot, as it does with wavelength). The colour of a spot of wavelength lambda
is the response of a Gaussian filter set to a delta at lambda, as a narrowband fibre spot would give.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["gaussian_filter_set", "narrowband_colours", "render_spots", "hex_centres", "SpotFrame",
           "synthetic_frame", "MS8_CENTRES_NM", "HALO_CUTOFF_LENGTHS"]

#: Band centres of the 8-band camera model (as slsim's spectra/ms8_filters.toml), nm; FWHM 50 nm.
MS8_CENTRES_NM = tuple(range(440, 721, 40))


def gaussian_filter_set(centres_nm, fwhm_nm, wavelength_nm) -> np.ndarray:
    """(C, L) transmissions exp(-4 ln 2 ((lambda - c) / FWHM)^2), peak 1, at ``wavelength_nm`` (L,)."""
    c = np.asarray(centres_nm, dtype=np.float64)[:, None]
    w = np.broadcast_to(np.asarray(fwhm_nm, dtype=np.float64), c.shape[:1])[:, None]
    return np.exp(-4.0 * np.log(2.0) * ((np.asarray(wavelength_nm, dtype=np.float64)[None, :] - c) / w) ** 2)


def narrowband_colours(wavelength_nm, *, centres_nm=MS8_CENTRES_NM, fwhm_nm=50.0) -> np.ndarray:
    """(N,) spot wavelengths, nm -> (N, C) channel responses of the Gaussian filter set to a delta."""
    return gaussian_filter_set(centres_nm, fwhm_nm, np.atleast_1d(wavelength_nm)).T


def _profile(rho: np.ndarray, kind: str) -> np.ndarray:
    if kind == "biweight":  # slsim's beam profile: (1 - rho^2)^2, compact support rho < 1
        return np.where(rho < 1.0, (1.0 - np.minimum(rho, 1.0) ** 2) ** 2, 0.0)
    if kind == "gaussian":  # exp(-rho^2 / (2 (1/2)^2)): the radius is 2 sigma, cut at 3 sigma
        return np.where(rho < 1.5, np.exp(-2.0 * rho**2), 0.0)
    raise ValueError(f"render_spots: profile must be 'biweight' or 'gaussian', got {kind!r}")


#: A halo is rendered out to this many decay lengths (its value there: e^-8 = 3e-4 of its peak).
HALO_CUTOFF_LENGTHS = 8.0


def render_spots(shape, centres_px, colours, *, radius_px: float = 6.0, amplitude=1.0,
                 profile: str = "biweight", background=0.0, noise_sigma: float = 0.0,
                 rng: np.random.Generator | None = None, halo_peak: float = 0.0,
                 halo_length_px=10.0) -> np.ndarray:
    """Render spots into an (H, W, C) float32 image, sampling the profile at pixel centres.

    shape : (H, W). centres_px : (N, 2) (u, v), OpenCV convention (pixel (j, i) has its centre at
    u = i, v = j). colours : (N, C) channel vector of each spot (scaled by ``amplitude``, scalar or
    (N,)). radius_px : support radius (biweight) or 2 sigma (gaussian), pixels. background : scalar
    or (C,) added everywhere. noise_sigma : standard deviation of additive Gaussian noise (needs
    ``rng`` for reproducibility; default generator seeded 0). halo_peak : a halo
    halo_peak x exp(-r / halo_length_px) (r px from the centre; length scalar or (N,)) is added to
    each spot's profile, same colour and amplitude, cut at ``HALO_CUTOFF_LENGTHS`` lengths.
    Overlapping spots add up.
    """
    h, w = shape
    centres = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    colours = np.asarray(colours, dtype=np.float64)
    colours = colours.reshape(len(centres), colours.shape[-1] if colours.ndim else 1)
    amp = np.broadcast_to(np.asarray(amplitude, dtype=np.float64), (len(centres),))
    halo_len = np.broadcast_to(np.asarray(halo_length_px, dtype=np.float64), (len(centres),))
    n_ch = colours.shape[1]
    image = np.zeros((h, w, n_ch), dtype=np.float64)
    core_reach = radius_px * (1.5 if profile == "gaussian" else 1.0)
    for (u, v), col, a, length in zip(centres, colours, amp, halo_len, strict=True):
        reach = max(core_reach, HALO_CUTOFF_LENGTHS * length) if halo_peak > 0 else core_reach
        i0, i1 = max(int(np.floor(u - reach)), 0), min(int(np.ceil(u + reach)) + 1, w)
        j0, j1 = max(int(np.floor(v - reach)), 0), min(int(np.ceil(v + reach)) + 1, h)
        if i0 >= i1 or j0 >= j1:
            continue
        jj, ii = np.mgrid[j0:j1, i0:i1]
        r = np.hypot(ii - u, jj - v)
        spot = _profile(r / radius_px, profile)
        if halo_peak > 0:
            spot = spot + np.where(r <= HALO_CUTOFF_LENGTHS * length, halo_peak * np.exp(-r / length), 0.0)
        image[j0:j1, i0:i1] += a * spot[:, :, None] * col[None, None, :]
    image += np.asarray(background, dtype=np.float64)
    if noise_sigma > 0:
        rng = np.random.default_rng(0) if rng is None else rng
        image += rng.normal(0.0, noise_sigma, image.shape)
    return image.astype(np.float32)


def hex_centres(n_rings: int, pitch_px: float, centre_px) -> np.ndarray:
    """(N, 2) (u, v) of a hexagon of ``n_rings`` rings (N = 1 + 3 n (n + 1); 127 for 6 rings)."""
    qr = [(q, r) for q in range(-n_rings, n_rings + 1) for r in range(-n_rings, n_rings + 1)
          if max(abs(q), abs(r), abs(q + r)) <= n_rings]
    q, r = np.array(qr, dtype=np.float64).T
    return np.stack([centre_px[0] + pitch_px * (q + 0.5 * r), centre_px[1] + pitch_px * np.sqrt(3) / 2 * r], 1)


@dataclass(frozen=True)
class SpotFrame:
    """A synthetic frame and its truth: image (H, W, C) float32; centres_px (N, 2) (u, v);
    wavelength_nm (N,); amplitude (N,); colours (N, C) unit colour vectors."""

    image: np.ndarray
    centres_px: np.ndarray
    wavelength_nm: np.ndarray
    amplitude: np.ndarray
    colours: np.ndarray


def synthetic_frame(*, shape=(768, 1024), n_rings: int = 6, pitch_px: float = 24.0, radius_px: float = 6.0,
                    jitter_px: float = 2.0, dynamic_range: float = 20.0, noise_sigma: float = 0.0,
                    centres_nm=MS8_CENTRES_NM, fwhm_nm: float = 50.0, profile: str = "biweight",
                    seed: int = 0) -> SpotFrame:
    """A probe-like frame: a jittered hexagon of spots (127 for 6 rings) in the image centre, each
    spot with a random wavelength in 420-750 nm (colour from the Gaussian filter set) and a random
    peak amplitude log-uniform in [1 / dynamic_range, 1] (dim blue spots are the paper's hard case).
    """
    rng = np.random.default_rng(seed)
    h, w = shape
    centres = hex_centres(n_rings, pitch_px, ((w - 1) / 2, (h - 1) / 2))
    centres = centres + rng.uniform(-jitter_px, jitter_px, centres.shape)
    wavelength = rng.uniform(420.0, 750.0, len(centres))
    raw = narrowband_colours(wavelength, centres_nm=centres_nm, fwhm_nm=fwhm_nm)
    colours = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    amplitude = np.exp(rng.uniform(-np.log(dynamic_range), 0.0, len(centres)))
    image = render_spots(shape, centres, colours, radius_px=radius_px, amplitude=amplitude, profile=profile,
                         noise_sigma=noise_sigma, rng=rng)
    return SpotFrame(image=image, centres_px=centres, wavelength_nm=wavelength, amplitude=amplitude,
                     colours=colours)
