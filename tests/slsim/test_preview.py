"""Previews: the display colour of each wavelength comes from a cited table (spectra/srgb_of_wavelength.csv)
that colour-science reproduces, and the sRGB transfer function is the standard's."""
from __future__ import annotations

import colour
import numpy as np

from slsim import preview
from slsim.grid import WAVELENGTH_GRID_NM


def _colour_science_rgb(wavelength_nm: np.ndarray) -> np.ndarray:
    """How the table was made (its header): CIE 1931 2 deg observer -> linear sRGB, clipped, max 1."""
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    xyz = np.array([colour.wavelength_to_XYZ(float(w), cmfs) for w in wavelength_nm])
    rgb = np.clip(colour.XYZ_to_sRGB(xyz, apply_cctf_encoding=False), 0.0, None)
    return rgb / np.maximum(rgb.max(axis=1, keepdims=True), 1e-12)


def test_the_wavelength_colour_table_is_colour_sciences_computation():
    rng = np.random.default_rng(4)
    sample = np.sort(rng.choice(WAVELENGTH_GRID_NM, 64, replace=False))
    # 1e-12: the table holds 17 significant digits of colour-science's float64 results; another CPU's
    # matrix product may round the last bits differently
    np.testing.assert_allclose(preview.channel_colours(sample), _colour_science_rgb(sample), rtol=0, atol=1e-12)
    wavelength_nm, table = preview.wavelength_colours()  # every row: a colour of largest component 1
    assert np.array_equal(wavelength_nm, WAVELENGTH_GRID_NM) and np.all(table.max(axis=1) == 1.0)
    assert preview.channel_colours([450.0])[0].argmax() == 2 and preview.channel_colours([650.0])[0].argmax() == 0


def test_srgb_codes_are_the_standard_transfer_function_rounded():
    """srgb_levels (a threshold lookup) = round(255 x colour-science's sRGB encoding) on a dense and a
    random sample, and either side of every threshold (1e-12 away: clear of float64 rounding, which
    can make a value within ~1e-16 of a threshold round either way in either computation)."""
    t = preview.srgb_thresholds()
    x = np.concatenate([np.linspace(0.0, 1.0, 100_001), np.random.default_rng(1).random(100_000),
                        t - 1e-12, t + 1e-12, [0.0, 1.0]])
    expected = np.round(255 * colour.cctf_encoding(x)).astype(np.uint8)
    assert np.array_equal(preview.srgb_levels(x), expected)
    assert preview.srgb_levels(np.array([0.0, 1.0])).tolist() == [0, 255]
    assert np.all(np.diff(t) > 0)  # one threshold per code: the lookup is well defined
