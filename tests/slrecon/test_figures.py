"""decode.png's drawing helpers (slrecon.figures) against their references."""
from __future__ import annotations

import numpy as np
from skimage.segmentation import find_boundaries

from slrecon.figures import inner_boundaries, Panel, wavelength_rgb


def test_inner_boundaries_equal_skimage():
    """The figure's segment edges are skimage's find_boundaries(mode="inner") (4-connected), exactly
    (integer labels: no tolerance), on random label images with touching and isolated segments."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        labels = rng.integers(0, 6, size=(int(rng.integers(1, 30)), int(rng.integers(1, 30)))).astype(np.int32)
        labels[rng.random(labels.shape) < 0.3] = 0
        assert np.array_equal(inner_boundaries(labels), find_boundaries(labels, mode="inner"))


def test_panel_fits_the_box_with_equal_scales_centred():
    """A 200 x 100 box into a 400 x 400 panel at (10, 20): scale 2 (the width limits), centred
    vertically; exact in binary floating point (powers of two)."""
    panel = Panel((10, 20, 400, 400), np.array([0.0, 0.0]), np.array([200.0, 100.0]))
    assert panel.scale == 2.0
    corners = panel.to_canvas(np.array([[0.0, 0.0], [200.0, 100.0]]))
    np.testing.assert_array_equal(corners, [[10.0, 120.0], [410.0, 320.0]])


def test_wavelength_colours_run_blue_to_red():
    """Turbo over 400-780 nm: 450 nm is bluer than it is red, 650 nm redder than it is blue; unknown
    wavelengths (NaN) get the middle colour; every component in [0, 1]."""
    rgb = wavelength_rgb(np.array([450.0, 650.0, np.nan, 590.0]))
    assert rgb[0, 2] > rgb[0, 0] and rgb[1, 0] > rgb[1, 2]
    assert np.array_equal(rgb[2], rgb[3])  # 590 nm is the map's middle, (590 - 400) / 380 = 0.5
    assert rgb.min() >= 0 and rgb.max() <= 1
