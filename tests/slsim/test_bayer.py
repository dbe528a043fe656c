"""The Bayer colour filter array: layout, and mosaic -> demosaic on smooth images."""
from __future__ import annotations

import numpy as np
import pytest

from slsim.bayer import cfa_channel, demosaic, mosaic


def test_cfa_layout_is_rggb():
    image = np.zeros((4, 6, 3), dtype=np.uint16)
    image[..., 0], image[..., 1], image[..., 2] = 100, 200, 300  # blue, green, red
    raw = mosaic(image)
    np.testing.assert_array_equal(raw[:2, :2], [[300, 200], [200, 100]])  # R G / G B
    np.testing.assert_array_equal(raw, np.tile([[300, 200], [200, 100]], (2, 3)))
    assert (cfa_channel(4, 6) == 1).mean() == 0.5  # half the sites are green


@pytest.mark.parametrize("method", ["bilinear", "ea"])
def test_constant_colour_survives_demosaicing_in_band_order(method):
    image = np.empty((32, 32, 3), dtype=np.uint16)
    image[...] = (1000, 20000, 40000)
    out = demosaic(mosaic(image), method=method)
    # away from the 2-px border OpenCV interpolates a constant exactly
    np.testing.assert_array_equal(out[2:-2, 2:-2], image[2:-2, 2:-2])


@pytest.mark.parametrize("method", ["bilinear", "ea"])
def test_smooth_image_round_trip(method):
    v, u = np.mgrid[0:96, 0:128] / 96.0
    smooth = np.stack([0.3 + 0.2 * np.sin(2 * u), 0.5 + 0.3 * np.cos(1.5 * v), 0.4 + 0.2 * u * v], axis=-1)
    image = np.round(smooth * 60000).astype(np.uint16)
    out = demosaic(mosaic(image), method=method).astype(np.float64)
    inner = (slice(4, -4), slice(4, -4))
    error = np.abs(out[inner] - image[inner]) / 60000
    # bilinear interpolation of a field curving on a ~100 px scale: error << 0.1 % of full scale
    assert error.max() < 1e-3


def test_bad_input():
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) image"):
        mosaic(np.zeros((4, 4, 8)))
    with pytest.raises(ValueError, match="uint8 or uint16"):
        demosaic(np.zeros((4, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="method: expected one of"):
        demosaic(np.zeros((4, 4), dtype=np.uint16), method="magic")
