"""Previews: the display colour of each wavelength comes from a cited table (spectra/srgb_of_wavelength.csv)
that colour-science reproduces, and the sRGB transfer function is the standard's."""
from __future__ import annotations

import colour
import numpy as np
import pytest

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


def test_srgb_encoding_is_the_standard_transfer_function():
    x = np.concatenate([np.linspace(0.0, 0.01, 1001), np.random.default_rng(1).random(10_000)])
    np.testing.assert_allclose(preview.srgb_encode(x), colour.cctf_encoding(x), rtol=0, atol=1e-15)
    assert preview.srgb_encode(np.array([0.0, 1.0])).tolist() == pytest.approx([0.0, 1.0], abs=1e-15)
