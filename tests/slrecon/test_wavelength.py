"""slrecon.wavelength: the lookup table of normalised filter responses (paper Section 2.3, Fig. 3)."""
from __future__ import annotations

import numpy as np
import pytest

from slrecon.synthetic import gaussian_filter_set
from slrecon.wavelength import WavelengthLUT

GRID = np.round(np.arange(380.0, 780.05, 0.1), 6)  # the simulator's 0.1 nm grid
MS8 = (np.arange(440.0, 721.0, 40.0), 50.0)  # centres 440..720 nm every 40, FWHM 50 nm
RGB_LIKE = (np.array([460.0, 540.0, 610.0]), np.array([60.0, 80.0, 80.0]))  # broad, little overlap in the blue
MS16 = (np.linspace(430.0, 730.0, 16), 30.0)


def _lut(bands, **kw) -> WavelengthLUT:
    return WavelengthLUT.from_filter_set(gaussian_filter_set(*bands, GRID), GRID, **kw)


def _delta_response(bands, wavelength_nm) -> np.ndarray:
    """(N, C): what each channel records for a delta-like (narrowband) source at each wavelength."""
    return gaussian_filter_set(*bands, wavelength_nm).T


@pytest.mark.parametrize("bands", [MS8, RGB_LIKE, MS16], ids=["8 bands", "3 bands", "16 bands"])
def test_narrowband_inputs_are_decoded_within_1nm(bands):
    lut = _lut(bands)
    assert lut.n_channels == len(bands[0])
    wl = np.arange(430.0, 740.001, 0.37)  # off the table's 0.1 nm grid on purpose
    response = _delta_response(bands, wl) * np.linspace(0.01, 100.0, wl.size)[:, None]  # any brightness
    est, unc = lut.estimate(response)
    # Noise-free: the parabolic refinement between 0.1 nm entries is good to ~1e-3 nm; the issue asks 1 nm.
    assert np.abs(est - wl).max() < 1.0
    assert np.abs(est - wl).max() < 0.01
    assert np.all(unc > 0) and np.all(np.isfinite(unc))


def test_rgb_is_more_uncertain_than_8_bands_in_the_blue():
    """Fig. 3's claim: with only the blue channel responding, RGB cannot place blue wavelengths."""
    blue = np.arange(425.0, 470.0, 1.0)
    unc_rgb = _lut(RGB_LIKE).estimate(_delta_response(RGB_LIKE, blue))[1]
    unc_ms8 = _lut(MS8).estimate(_delta_response(MS8, blue))[1]
    # Measured: ~6 nm (RGB-like) vs ~0.5 nm (8 bands) for the same 0.01 rad colour noise; ask 3x.
    assert np.median(unc_rgb) > 3.0 * np.median(unc_ms8)
    assert np.all(unc_rgb > unc_ms8)
    speed_rgb = _lut(RGB_LIKE).angular_speed_rad_per_nm
    speed_ms8 = _lut(MS8).angular_speed_rad_per_nm
    assert np.median(speed_rgb[:400]) < np.median(speed_ms8[:400])  # 420-460 nm


def test_real_filter_sets_show_the_same_blue_end_ambiguity():
    """The shipped curves (Nikon D5100 RGB, modelled 8-band), read without the simulator."""
    from slio.filters import load_filter_set

    sets = {name: load_filter_set(name) for name in ("rgb", "ms8")}
    luts = {name: WavelengthLUT.from_filter_set(fs.transmission, fs.wavelength_nm) for name, fs in sets.items()}
    blue = np.arange(425.0, 460.0, 1.0)
    unc = {name: luts[name].estimate(fs.response(blue))[1] for name, fs in sets.items()}
    assert np.median(unc["rgb"]) > 3.0 * np.median(unc["ms8"])


def test_uncertainty_covers_noisy_estimates():
    """Bounded randomized: colour vectors with ~0.01 rad of angular noise (the default noise floor)
    are decoded within the reported uncertainty in >= 85 % of the cases (8 bands: ~100 %)."""
    rng = np.random.default_rng(7)
    for bands, min_fraction in ((MS8, 0.95), (RGB_LIKE, 0.85)):
        lut = _lut(bands)
        wl = rng.uniform(430.0, 740.0, 400)
        v = _delta_response(bands, wl)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        noisy = np.clip(v + rng.normal(0.0, 0.01 / np.sqrt(v.shape[1]), v.shape), 0.0, None)
        est, unc = lut.estimate(noisy)
        assert np.mean(np.abs(est - wl) <= unc) >= min_fraction


def test_ambiguous_colour_gets_the_span_of_both_minima():
    """A filter set whose normalised response repeats (two bands, a 'hue' seen twice) is ambiguous:
    the uncertainty spans the two candidate wavelengths instead of the local curvature."""
    wl = GRID
    t = np.stack([1.0 + np.cos(2 * np.pi * (wl - 400.0) / 200.0), 1.0 + np.sin(2 * np.pi * (wl - 400.0) / 200.0)])
    lut = WavelengthLUT.from_filter_set(t, wl, range_nm=(420.0, 720.0))
    probe = lut.response([460.0])[0]  # repeats at 660 nm (period 200 nm)
    est, unc = lut.estimate(probe)
    assert est == pytest.approx(460.0, abs=0.5) or est == pytest.approx(660.0, abs=0.5)
    assert unc >= 99.0  # half of the 200 nm between the two minima


def test_estimate_edge_cases_and_errors():
    lut = _lut(MS8)
    with pytest.warns(RuntimeWarning, match="zero or non-finite"):
        est, unc = lut.estimate(np.array([[0.0] * 8, [np.nan] * 8, [1.0] + [0.0] * 7]))
    assert np.isnan(est[:2]).all() and np.isnan(unc[:2]).all() and np.isfinite(est[2])
    single, _ = lut.estimate(_delta_response(MS8, np.array([550.0]))[0])
    assert single == pytest.approx(550.0, abs=0.01)
    with pytest.raises(ValueError, match=r"\(N, 8\)"):
        lut.estimate(np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"transmission \(C, L\)"):
        WavelengthLUT.from_filter_set(np.ones((3, 5)), np.arange(4.0))
    with pytest.raises(ValueError, match="do not respond"):
        WavelengthLUT.from_filter_set(gaussian_filter_set([500.0], 10.0, GRID), GRID, range_nm=(700.0, 750.0))
    assert lut.response([500.0, 600.0]).shape == (2, 8)
