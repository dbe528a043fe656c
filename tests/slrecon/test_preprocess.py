"""slrecon.preprocess: colour vectors, spectral angle (eq. 1), Gaussian smoothing, specular removal."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from slrecon.preprocess import colour_vectors, remove_specular, smooth, spectral_angle
from slrecon.synthetic import narrowband_colours, render_spots


def _random_image(rng: np.random.Generator, shape=(17, 23, 8), dtype=np.float32) -> np.ndarray:
    image = rng.uniform(0.0, 1.0, shape).astype(dtype)
    image[3, 4] = 0.0  # a black pixel
    return image


# --- colour vectors and spectral angle ----------------------------------------------------------------

@pytest.mark.parametrize("n_channels", [1, 3, 8, 16])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_colour_vectors_are_unit_or_zero(n_channels, dtype):
    rng = np.random.default_rng(n_channels)
    image = _random_image(rng, (9, 11, n_channels), dtype)
    before = image.copy()
    v = colour_vectors(image)
    assert v.shape == image.shape and v.dtype == dtype
    norm = np.linalg.norm(v.astype(np.float64), axis=-1)
    black = np.linalg.norm(image, axis=-1) == 0
    # float32 rounding of a division and a norm: a few ulp
    np.testing.assert_allclose(norm[~black], 1.0, atol=1e-6 if dtype == np.float32 else 1e-14)
    assert np.all(v[black] == 0)
    np.testing.assert_array_equal(image, before)  # input not modified


def test_colour_vectors_nonfinite_pixels_are_zero():
    image = np.ones((2, 2, 3))
    image[0, 0, 1] = np.nan
    image[1, 1, 2] = np.inf
    v = colour_vectors(image)
    assert np.all(v[0, 0] == 0) and np.all(v[1, 1] == 0)
    np.testing.assert_allclose(v[0, 1], 1 / np.sqrt(3))


def test_colour_vectors_reject_integers():
    with pytest.raises(ValueError, match="floating-point"):
        colour_vectors(np.ones((2, 2, 3), dtype=np.uint16))


def test_spectral_angle_identical_orthogonal_and_scale_invariant():
    rng = np.random.default_rng(1)
    for _ in range(50):  # bounded randomized: 50 random non-negative vectors of 3..16 channels
        c = int(rng.integers(3, 17))
        a = rng.uniform(0.01, 1.0, c)
        # identical and scaled copies: 0 (the atan2 form is exact to rounding, ~1e-16 rad)
        assert spectral_angle(a, a) == pytest.approx(0.0, abs=1e-12)
        assert spectral_angle(a, a * rng.uniform(1e-6, 1e6)) == pytest.approx(0.0, abs=1e-12)
        b = rng.uniform(0.0, 1.0, c)
        s1, s2 = rng.uniform(1e-3, 1e3, 2)
        assert spectral_angle(s1 * a, s2 * b) == pytest.approx(spectral_angle(a, b), abs=1e-12)
        # eq. 1 written with arccos, away from parallel where arccos is accurate
        ref = np.arccos(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
        assert spectral_angle(a, b) == pytest.approx(ref, abs=1e-9)
        assert 0.0 <= spectral_angle(a, b) <= np.pi / 2 + 1e-12  # non-negative inputs: 0..90 deg
    eye = np.eye(8)
    np.testing.assert_allclose(spectral_angle(eye[:, None, :], eye[None, :, :]),
                               np.where(np.eye(8, dtype=bool), 0.0, np.pi / 2), atol=1e-15)


def test_spectral_angle_broadcasts_and_handles_black():
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 1, (5, 1, 8))
    b = rng.uniform(0, 1, (1, 4, 8))
    assert spectral_angle(a, b).shape == (5, 4)
    assert spectral_angle(np.zeros(3), np.ones(3)) == pytest.approx(np.pi / 2)  # black: defined as pi/2
    with pytest.raises(ValueError, match="channel counts"):
        spectral_angle(np.ones(3), np.ones(4))


# --- smoothing ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_smooth_is_the_papers_gaussian(dtype):
    rng = np.random.default_rng(3)
    image = _random_image(rng, (20, 30, 8), dtype)
    before = image.copy()
    out = smooth(image)
    assert out.shape == image.shape and out.dtype == dtype
    # Reference: scipy's sampled Gaussian, sigma 1, radius 3 (7x7), mirror borders (= BORDER_REFLECT_101).
    ref = ndi.gaussian_filter(image.astype(np.float64), sigma=(1, 1, 0), truncate=3.0, mode="mirror")
    np.testing.assert_allclose(out, ref, atol=1e-6)  # float32 accumulation in OpenCV
    np.testing.assert_array_equal(image, before)
    const = np.full((10, 12, 3), 0.25, dtype)
    np.testing.assert_allclose(smooth(const), const, rtol=1e-6)  # normalised kernel
    np.testing.assert_array_equal(smooth(image, sigma=0), image)
    with pytest.raises(ValueError, match="odd"):
        smooth(image, ksize=6)


def test_smooth_single_channel_and_tiny_images():
    image = np.zeros((1, 1, 1), np.float32)
    assert smooth(image).shape == (1, 1, 1)
    assert smooth(np.ones((2, 3, 1), np.float32)).shape == (2, 3, 1)


# --- specular removal -----------------------------------------------------------------------------------

def _tissue_with_spots_and_highlight(n_channels=8):
    """A smooth coloured background (linear ramps), four coloured spots and a saturated white blob."""
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    base = np.stack([0.10 + 0.05 * c / n_channels + 0.0004 * xx + 0.0003 * yy for c in range(n_channels)], axis=-1)
    centres = np.array([[30.0, 30.0], [130.0, 30.0], [30.0, 95.0], [130.0, 95.0]])
    colours = narrowband_colours([450.0, 520.0, 600.0, 700.0])
    if n_channels == 3:
        colours = colours[:, [0, 3, 6]]
    spots = render_spots((h, w), centres, colours, radius_px=7.0, amplitude=1.5).astype(np.float64)
    clean = base + spots
    r = np.hypot(xx - 80.0, yy - 60.0)
    blob = np.clip((8.0 - r) / 2.0, 0.0, None)  # cone: saturates the image for r <~ 6.3 px, 0 beyond 8 px
    image = np.minimum(clean + blob[..., None], 1.0).astype(np.float32)
    return image, clean.astype(np.float32), r


@pytest.mark.parametrize("n_channels", [3, 8])
def test_remove_specular_restores_the_blob_and_leaves_spots(n_channels):
    image, clean, r = _tissue_with_spots_and_highlight(n_channels)
    before = image.copy()
    out, mask = remove_specular(image)
    np.testing.assert_array_equal(image, before)
    assert out.dtype == image.dtype and out.shape == image.shape
    assert mask[r < 8.0].all()  # the whole highlight, its unsaturated rim too (via the dilation)
    assert mask.sum() < np.pi * 10.0**2  # ... and no more: saturated r 6.3 + dilation 3 px
    # Restored from the surroundings: the background is a smooth ramp, Telea inpainting of a disc of
    # radius ~12 px recovers it within 3 % of its level (~0.15).
    err = np.abs(out[mask] - clean[mask]) / clean[mask]
    assert err.max() < 0.03
    # Pixels outside the mask, spots included, are bit for bit unchanged.
    np.testing.assert_array_equal(out[~mask], image[~mask])


def test_remove_specular_without_highlight_changes_nothing():
    _, clean, _ = _tissue_with_spots_and_highlight()
    out, mask = remove_specular(clean)  # brightest pixels are coloured spot centres, not white
    assert not mask.any()
    np.testing.assert_array_equal(out, clean)


def test_remove_specular_explicit_threshold_and_errors():
    image, _, r = _tissue_with_spots_and_highlight()
    _, mask = remove_specular(image, threshold=7.9, dilation_px=0)  # channel sum of saturated pixels: 8
    assert mask.any() and not mask[r > 6.5].any()
    with pytest.raises(ValueError, match=r"\(H, W, C\)"):
        remove_specular(image[..., 0])
    with pytest.raises(ValueError, match="floating-point"):
        remove_specular((image * 255).astype(np.uint8))


def test_remove_specular_all_white_and_nan_images_do_not_crash():
    with pytest.warns(RuntimeWarning, match="whole image"):
        out, mask = remove_specular(np.ones((8, 9, 3), np.float32))
    assert not mask.any() and np.all(out == 1)
    image, _, _ = _tissue_with_spots_and_highlight()
    image[5, 5, 2] = np.nan
    with pytest.warns(RuntimeWarning, match="non-finite"):
        out, _ = remove_specular(image)
    assert np.isfinite(out).all()


def test_remove_specular_small_highlight_among_brighter_coloured_spots():
    """A highlight smaller than 0.1 % of the image: the percentile then also admits the brightest
    spot pixels, and only the colour test (near white) keeps them out of the mask."""
    h, w = 300, 400
    base = np.full((h, w, 8), 0.05)
    centres = np.array([[60.0 + 70.0 * i, 80.0 + 60.0 * (i % 3)] for i in range(5)])
    spots = render_spots((h, w), centres, narrowband_colours(np.linspace(450.0, 700.0, 5)), radius_px=8.0,
                         amplitude=3.0)
    image = base + spots
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - 200.0, yy - 250.0)
    image[r <= 2.5] = 0.9  # white, 21 px, channel sum 7.2
    image = image.astype(np.float32)
    s = image.sum(axis=2)
    assert np.mean(s >= 7.2) < 0.001  # the highlight is < 0.1 % of the pixels ...
    assert np.percentile(s, 99.9) < s[r > 10].max()  # ... so spot centres pass the intensity test
    out, mask = remove_specular(image)
    assert mask[r <= 2.5].all() and not mask[r > 2.5 + 3.5].any()  # highlight + dilation, no spot pixel
    np.testing.assert_allclose(out[r <= 2.5], 0.05, rtol=0.03)  # flat background restored


def test_fast_percentile_and_medians_equal_numpys():
    """The partition-based order statistics the decoder uses must give numpy's values to the bit
    (np.percentile's linear interpolation, np.median's mean of the two middle values)."""
    from slrecon.preprocess import row_medians, fast_percentile, top_percentile

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 1000, 1001, 65536):
        a = rng.normal(size=n) * 37.0
        a[: n // 3] = np.round(a[: n // 3])  # ties
        for q in (0.0, 12.5, 50.0, 99.9, 100.0):
            assert fast_percentile(a, q) == np.percentile(a, q)
        rows = rng.normal(size=(4, n))
        assert np.array_equal(row_medians(rows), np.median(rows, axis=-1))
        assert row_medians(a) == np.median(a) and row_medians(a).shape == ()
        cube = rng.normal(size=(2, 3, n))
        assert np.array_equal(row_medians(cube), np.median(cube, axis=-1))
        scratch = rows.copy()  # in place: the same medians, the rows' values kept (reordered)
        assert np.array_equal(row_medians(scratch, overwrite=True), np.median(rows, axis=-1))
        assert np.array_equal(np.sort(scratch, axis=-1), np.sort(rows, axis=-1))
        view = rows[:, ::2]  # not contiguous: partitioned in a copy, the input left alone
        before = view.copy()
        assert np.array_equal(row_medians(view, overwrite=True), np.median(before, axis=-1))
        assert np.array_equal(view, before)
        for q in (99.0, 99.9, 100.0):  # the highlight threshold and the pixels above it
            for values in (a, np.sort(a)):  # sorted: the subsample's bound is systematically off
                t, idx = top_percentile(values, q)
                assert t == np.percentile(values, q) and np.array_equal(idx, np.flatnonzero(values >= t))


def test_remove_specular_with_the_callers_intensity_is_the_same():
    """``intensity`` is only a precomputed channel sum: the result must not change."""
    from slrecon.preprocess import channel_sum

    rng = np.random.default_rng(4)
    img = rng.uniform(0, 0.2, (60, 80, 3)).astype(np.float32)
    img[20:26, 30:36] = 1.0  # a white highlight
    a, ma = remove_specular(img)
    b, mb = remove_specular(img, intensity=channel_sum(img))
    assert ma.any() and np.array_equal(ma, mb) and np.array_equal(a, b)
