"""Property-based robustness of the decoder (hypothesis): no input crashes it.

Valid images, float32/float64/uint16, 16-96 px, 1-16 channels (random, all dark, saturated, one
spot, spot-free, several spots, the probe's pattern; optionally clipped like a saturating sensor
and, in float, with NaN/inf sprinkled in) go through ``decode_image`` (against a small probe-like
reference pattern with as many channels), ``segment`` (every method) and the pre-processing
functions: they return a well-formed result, empty or partial, with a warning that says why when
nothing is found. Invalid inputs (channel count vs the reference/filter set, wrong ndim, a dtype
that is not a real number) raise a DecodeError/ValueError that names the problem.

Examples are derandomized (the same every run) and no example database is written. The defects
these tests found are fixed; the last one (dead pixels in a saturated image) has its own test at the end.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slrecon.decode import DECODE_METHODS, DecodeError, decode_image
from slio.filters import FilterSet
from slrecon.geometry import Calibration
from slrecon.preprocess import check_image, colour_vectors, remove_specular, smooth, spectral_angle
from slrecon.reference import ReferencePattern
from slrecon.segment import SEGMENT_METHODS, SegmentationWarning, segment
from slrecon.synthetic import gaussian_filter_set, render_spots
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane

ROBUST = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow])
KINDS = ("random", "dark", "saturated", "single_spot", "spot_free", "spots", "probe")
FULL_SCALE = {"float32": 1.0, "float64": 1.0, "uint16": 60000.0}


@lru_cache(maxsize=None)
def _setup(n_channels: int) -> tuple[FilterSet, ReferencePattern]:
    """A Gaussian filter set of C bands over 440-720 nm (FWHM 50 nm) and a 19-fibre probe seen by a
    96 x 96 px camera (spots ~12 px apart on the 100 mm plane)."""
    wl = np.arange(380.0, 781.0)
    filters = FilterSet(spec=f"test-{n_channels}", names=tuple(f"b{i}" for i in range(n_channels)), wavelength_nm=wl,
                        transmission=gaussian_filter_set(np.linspace(440.0, 720.0, n_channels), 50.0, wl))
    cal = Calibration.from_dict(probe_calibration(n_rings=2, pitch_rad=0.15, image_size_px=(96, 96)))
    return filters, ReferencePattern.from_calibration(cal, filters)


@dataclass(frozen=True)
class Case:
    """One drawn image, built from these parameters (drawing every pixel through hypothesis would
    be slow, and the parameters are a readable report of a failing example)."""

    kind: str
    shape: tuple[int, int, int]
    dtype: str
    seed: int
    clip: bool
    non_finite: bool

    @cached_property
    def built(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(image (H, W, C) of ``dtype`` in units of ``FULL_SCALE``, centre (u, v) px of the single spot)."""
        h, w, c = self.shape
        filters, ref = _setup(c)
        rng = np.random.default_rng(self.seed)
        centre = None
        if self.kind == "random":
            img = rng.random((h, w, c)) * 10.0 ** rng.uniform(-6, 0)
        elif self.kind == "dark":
            img = np.zeros((h, w, c))
        elif self.kind == "saturated":
            img = np.ones((h, w, c))
        elif self.kind == "spot_free":  # a smooth background and faint noise
            ramp = np.linspace(0.0, rng.uniform(0, 0.2), w)[None, :, None]
            img = rng.uniform(0, 0.1) + ramp + rng.normal(0, 1e-3, (h, w, c))
        else:
            if self.kind == "single_spot":  # a narrowband spot, as a fibre makes
                r = rng.uniform(2.5, 6.0)
                centre = rng.uniform(r + 1, [w - r - 2, h - r - 2])
                uv, colours, radius = centre[None], filters.response(rng.uniform(420, 750)), r
            elif self.kind == "spots":  # any colours, overlapping, cut by the border
                uv = rng.uniform(-5, [w + 5, h + 5], (rng.integers(1, 30), 2))
                colours, radius = rng.uniform(0.0, 1.0, (len(uv), c)), rng.uniform(1.0, 8.0)
            else:  # "probe": the reference's own fibres on a tilted plane
                cal = ref.calibration
                uv, _, ok = spots_on_plane(cal, [0.0, 0.0, rng.uniform(80, 130)], [rng.uniform(-0.3, 0.3), 0.0, -1.0])
                uv, colours, radius = uv[ok], filters.response(cal.centre_wavelength_nm[ok]), 3.0
            amplitude = rng.uniform(0.3, 1.0, len(uv)) / np.maximum(colours.max(axis=1), 1e-3)
            img = render_spots((h, w), uv, colours, radius_px=radius, amplitude=amplitude,
                               noise_sigma=rng.uniform(0, 0.01), background=rng.uniform(0, 0.05), rng=rng)
            if self.clip:
                img = np.minimum(img * rng.uniform(1, 5), 1.0)
        img = np.asarray(img, dtype=np.float64) * FULL_SCALE[self.dtype]
        if self.dtype == "uint16":
            img = np.clip(np.round(img), 0, 65535)
        elif self.non_finite:
            bad = rng.random((h, w, c)) < rng.uniform(0, 0.05)
            img[bad] = rng.choice([np.nan, np.inf, -np.inf], size=int(bad.sum()))
        return img.astype(self.dtype), centre

    @property
    def image(self) -> np.ndarray:
        return self.built[0]


def images(kinds=KINDS, dtypes=("float32", "float64", "uint16"), non_finite=True, min_channels=1):
    """Cases of 16-96 px, ``min_channels``-16 channels; NaN/inf only in float images."""
    shape = st.tuples(st.integers(16, 96), st.integers(16, 96), st.integers(min_channels, 16))
    return st.builds(Case, kind=st.sampled_from(kinds), shape=shape, dtype=st.sampled_from(dtypes),
                     seed=st.integers(0, 2**32 - 1), clip=st.booleans(),
                     non_finite=st.booleans() if non_finite else st.just(False))


def _zero_non_finite(image: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(image), image, 0).astype(image.dtype)


def _check_spots(labels, centroids, area, colour, shape, n_channels):
    """The per-spot arrays of a Segmentation or DecodeResult are consistent and in the image."""
    h, w = shape
    n = len(centroids)
    assert labels.shape == (h, w) and labels.min() >= 0 and labels.max() <= n
    assert set(np.unique(labels[labels > 0])) == set(range(1, n + 1))
    assert centroids.shape == (n, 2) and np.isfinite(centroids).all()
    assert np.all((centroids >= -0.5) & (centroids <= [w - 0.5, h - 0.5]))
    np.testing.assert_array_equal(area, np.bincount(labels.ravel(), minlength=n + 1)[1:])
    assert colour.shape == (n, n_channels) and np.isfinite(colour).all()
    norm = np.linalg.norm(colour, axis=1)
    assert np.all((np.abs(norm - 1) < 1e-5) | (norm == 0))


def _decode(image, method="fast", **kwargs):
    """decode_image against ``_setup``'s reference: (result, the warnings it emitted)."""
    filters, ref = _setup(image.shape[2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = decode_image(image, ref, method=method, filters=filters, **kwargs)
    return res, [str(w.message) for w in caught]


@ROBUST
@given(images(), st.sampled_from(tuple(DECODE_METHODS)), st.booleans())
def test_decode_image_never_crashes(case, method, specular):
    image = case.image
    res, caught = _decode(image, method, specular=specular)
    _check_spots(res.labels, res.centroids_px, res.area_px, res.colour, image.shape[:2], image.shape[2])
    n, ident = res.n_spots, res.identification
    n_fibres = _setup(image.shape[2])[1].n_fibres
    assert ident.fibre.shape == (n,) and np.all((ident.fibre >= -1) & (ident.fibre < n_fibres))
    fibres = ident.fibre[ident.fibre >= 0]
    assert len(np.unique(fibres)) == len(fibres)  # a fibre makes one spot at most
    assert np.all((ident.confidence >= 0) & (ident.confidence <= 1))
    assert np.all(ident.confidence[ident.fibre < 0] == 0)
    assert not np.any(res.colour_sigma < 0) and res.wavelength_nm.shape == (n,)
    if n == 0:  # an empty result says why: nothing found (a warning), or only specks too small to be spots
        assert res.dropped_small or res.info["segment_warnings"], caught
    if case.kind in ("dark", "saturated") and not case.non_finite:
        assert n == 0 and any("no spots" in w for w in res.info["segment_warnings"])
    if not np.isfinite(image).all():
        assert any("non-finite" in w for w in caught + res.info["segment_warnings"])


@ROBUST
@given(images(kinds=("single_spot",), non_finite=False, min_channels=3), st.sampled_from(tuple(DECODE_METHODS)))
def test_one_spot_is_found_once(case, method):
    image, centre = case.built
    res, _ = _decode(image, method)
    assert res.n_spots == 1
    assert np.hypot(*(res.centroids_px[0] - centre)) < 0.5


@ROBUST
@given(images(kinds=("dark", "saturated", "spot_free"), non_finite=False), st.sampled_from(tuple(DECODE_METHODS)))
def test_no_spots_in_a_spot_free_image(case, method):
    res, _ = _decode(case.image, method)
    assert res.n_spots == 0 and res.info["segment_warnings"]


@ROBUST
@given(images(dtypes=("float32", "float64")), st.sampled_from(tuple(SEGMENT_METHODS)))
def test_segment_never_crashes(case, method):
    image = case.image
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seg = segment(image, method=method)
    _check_spots(seg.labels, seg.centroids_px, seg.area_px, seg.colour, image.shape[:2], image.shape[2])
    assert seg.n_spots <= seg.n_maxima and seg.intensity.shape == (seg.n_spots,)
    if seg.n_spots == 0:
        assert any(issubclass(w.category, SegmentationWarning) for w in caught)
    if not np.isfinite(image).all():
        assert any("non-finite" in str(w.message) for w in caught)


@ROBUST
@given(images(dtypes=("float32", "float64")))
def test_preprocessing_never_crashes(case):
    image = case.image
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out, mask = remove_specular(image)
        blurred = smooth(image)
        vec = colour_vectors(image)
    assert out.shape == image.shape and out.dtype == image.dtype and np.isfinite(out).all()
    assert mask.shape == image.shape[:2] and mask.dtype == bool
    np.testing.assert_array_equal(out[~mask], _zero_non_finite(image)[~mask])  # only highlights change
    assert blurred.shape == image.shape and blurred.dtype == image.dtype and np.isfinite(blurred).all()
    norm = np.linalg.norm(vec, axis=2)
    assert np.all((np.abs(norm - 1) < 1e-3) | (norm == 0))
    angle = spectral_angle(image, np.ones(image.shape[2]))
    assert angle.shape == image.shape[:2] and np.all((angle >= 0) & (angle <= np.pi))


# --- invalid input: a clear error -------------------------------------------------------------------

@ROBUST
@given(st.integers(1, 16), st.integers(1, 16), st.sampled_from(tuple(DECODE_METHODS)))
def test_channel_count_must_match_the_filter_set(c_image, c_filters, method):
    image = np.zeros((24, 32, c_image), np.float32)
    filters, ref = _setup(c_filters)
    if c_image == c_filters:
        decode_image(image, ref, method=method, filters=filters)
        return
    with pytest.raises(DecodeError, match=f"has {c_image} channels"):
        decode_image(image, ref, method=method, filters=filters)
    with pytest.raises(DecodeError, match=f"filters: {c_filters} channels"):
        decode_image(image, _setup(c_image)[1], method=method, filters=filters)


@pytest.mark.parametrize("shape", [(), (32,), (24, 32), (2, 24, 32, 3), (1, 1, 24, 32, 3)])
def test_wrong_ndim_is_refused(shape):
    image = np.zeros(shape, np.float32)
    with pytest.raises(DecodeError, match=r"expected \(H, W, C\)"):
        decode_image(image, _setup(3)[1])
    for fn in (segment, remove_specular, smooth, check_image):
        with pytest.raises(ValueError, match="ndim 3"):
            fn(image)


@pytest.mark.parametrize("dtype", [np.uint16, np.int32, np.bool_, np.complex64, object])
def test_segment_and_preprocess_refuse_non_float_dtypes(dtype):
    image = np.ones((24, 32, 3)).astype(dtype)
    for fn in (segment, remove_specular, smooth, check_image):
        with pytest.raises(ValueError, match=f"floating-point dtype.*got {np.dtype(dtype)}"):
            fn(image)


# --- defects the properties above found, now fixed: dtype, channel_scale, NaN without specular removal, one channel


@pytest.mark.parametrize("dtype", [np.bool_, np.complex64, object])
def test_decode_image_refuses_non_numeric_dtypes(dtype):
    image = render_spots((32, 48), [[20.0, 16.0]], [[1.0, 0.5, 0.2]], radius_px=4).astype(dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            decode_image(image, _setup(3)[1])
            error = None
        except DecodeError as exc:
            error = exc
    assert error is not None and "dtype" in str(error)


def test_channel_scale_of_the_wrong_length_is_named():
    with pytest.raises(ValueError) as exc:
        decode_image(np.zeros((24, 32, 3), np.float32), _setup(3)[1], channel_scale=[1.0, 2.0])
    assert "channel_scale" in str(exc.value)


@pytest.mark.parametrize("halo", [True, False])
def test_nan_pixels_count_as_zero_without_specular_removal(halo):
    image = Case("probe", (96, 96, 3), "float32", seed=3, clip=False, non_finite=False).image.copy()
    image[np.random.default_rng(0).random(image.shape) < 0.01] = np.nan
    a, _ = _decode(image, specular=False, halo=halo)
    b, _ = _decode(_zero_non_finite(image), specular=False, halo=halo)
    assert a.n_spots == b.n_spots
    np.testing.assert_allclose(a.colour, b.colour, atol=1e-6)
    np.testing.assert_allclose(a.colour_sigma, b.colour_sigma, rtol=1e-4)


def test_a_single_channel_spot_survives_specular_removal():
    image = Case("single_spot", (16, 16, 1), "float32", seed=0, clip=True, non_finite=False).image
    res, _ = _decode(image)
    assert res.n_spots == 1


# --- defects found here, fixed: regression tests ------------------------------------------------------------

@pytest.mark.parametrize("method", tuple(DECODE_METHODS))
def test_dead_pixels_in_a_saturated_image_make_no_spots(method):
    # Was: the noise estimate of a flat bright image is 0, so every plateau between dead pixels was a
    # maximum (55 "spots") and the normalized cut spent minutes on one 690-node block with K = 104.
    # Now a flat bright image (median > 0.9 x max) is refused with a warning (segment.find_foreground), and
    # such blocks go to dense eigh (segment._smallest_eigh).
    image = np.ones((64, 64, 8), np.float32)
    image[np.random.default_rng(0).random(image.shape) < 0.01] = 0.0
    res, caught = _decode(image, method)
    assert res.n_spots == 0
    assert any("flat and bright" in w for w in caught + res.info["segment_warnings"])
