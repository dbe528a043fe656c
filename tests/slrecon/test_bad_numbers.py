"""Property-based (hypothesis): non-finite and out-of-range numbers in any field of a calibration, and
in decode_image's channel_scale, give a valid object or an InputError, never another exception.

A valid calibration is then used as a decoder would (checked against its image size, projected,
turned into a reference pattern), and must work or raise an InputError there too. Examples are
derandomized (the same every run) and few (each builds a reference pattern or decodes an image).
"""
from __future__ import annotations

import json
import math
import warnings
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slio.errors import InputError
from slio.filters import FilterSet
from slrecon.decode import decode_image
from slrecon.geometry import Calibration
from slrecon.reference import ReferencePattern
from slrecon.synthetic import gaussian_filter_set, render_spots
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane

FEW = settings(max_examples=30, deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow])
SIZE_PX = (96, 72)
#: numbers that break code that trusts them: non-finite, zero, negative, tiny, huge, float64's extremes
BAD_NUMBERS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e-300, 5e-324, 1e10,
                                         -1e10, 1e300, -1e300, 1.7976931348623157e308]),
                        st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**70, 2**70))


@lru_cache(maxsize=None)
def _filters() -> FilterSet:
    wl = np.arange(380.0, 781.0)
    return FilterSet(spec="test-3", names=("b0", "b1", "b2"), wavelength_nm=wl,
                     transmission=gaussian_filter_set(np.array([470.0, 560.0, 650.0]), 60.0, wl))


def _base() -> dict:
    """A 19-fibre probe-like calibration of a 96 x 72 px camera."""
    return probe_calibration(n_rings=2, pitch_rad=0.15, image_size_px=SIZE_PX)


def _fields(base: dict) -> list[tuple[str, tuple[int, ...]]]:
    """Every number of the calibration dict: (key, index into it)."""
    out = [("K", (i, j)) for i in range(3) for j in range(3)]
    out += [("distortion", (i,)) for i in range(len(base["distortion"]))]
    out += [("projector_centre_mm", (i,)) for i in range(3)]
    out += [("ray_direction", (f, i)) for f in (0, 7, 18) for i in range(3)]
    out += [("image_size_px", (i,)) for i in range(2)]
    out += [("centre_wavelength_nm", (f,)) for f in (0, 18)]
    return out


FIELDS = _fields(_base())


@st.composite
def bad_calibrations(draw) -> tuple[dict, list]:
    """The base calibration with 1-3 of its numbers replaced by BAD_NUMBERS: (dict, the edits)."""
    d = json.loads(json.dumps(_base()))
    edits = draw(st.lists(st.tuples(st.sampled_from(FIELDS), BAD_NUMBERS), min_size=1, max_size=3))
    for (key, index), value in edits:
        node = d[key]
        for i in index[:-1]:
            node = node[i]
        node[index[-1]] = value
    return d, edits


def _check_valid(cal: Calibration) -> None:
    """What every user of a Calibration relies on."""
    assert cal.K.shape == (3, 3) and np.isfinite(cal.K).all() and cal.K[0, 0] > 0 and cal.K[1, 1] > 0
    assert np.isfinite(cal.distortion).all() and np.isfinite(cal.projector_centre_mm).all()
    np.testing.assert_allclose(np.linalg.norm(cal.ray_direction, axis=1), 1.0, rtol=1e-12)
    assert cal.image_size_px is None or all(isinstance(n, int) and n >= 1 for n in cal.image_size_px)
    assert cal.centre_wavelength_nm is None or np.isfinite(cal.centre_wavelength_nm).all()


@FEW
@given(bad_calibrations())
def test_bad_numbers_in_a_calibration_give_a_valid_one_or_an_input_error(case):
    d, edits = case
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning (numpy's overflow) would be a second line before the error
        try:
            cal = Calibration.from_dict(d, where="calib.json")
        except InputError as exc:
            assert str(exc).startswith("calib.json: "), exc
            return
    _check_valid(cal)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (a calibration may be valid and see few of its spots)
        try:
            cal.check_image_size(*SIZE_PX, image="image.npy")
            ReferencePattern.from_calibration(cal, _filters())
            cal.project(cal.projector_centre_mm + 100.0 * cal.ray_direction)
        except InputError:
            pass


@lru_cache(maxsize=None)
def _scene() -> tuple[np.ndarray, ReferencePattern]:
    """A 96 x 72 image of the base probe's spots on the 100 mm plane, and its reference pattern."""
    cal = Calibration.from_dict(_base())
    filters = _filters()
    uv, _, ok = spots_on_plane(cal, [0.0, 0.0, 100.0], [0.0, 0.0, -1.0])
    image = render_spots(SIZE_PX[::-1], uv[ok], filters.response(cal.centre_wavelength_nm[ok]), radius_px=3.0,
                         noise_sigma=0.002, background=0.01, rng=np.random.default_rng(0))
    return image, ReferencePattern.from_calibration(cal, filters)


@FEW
@given(st.one_of(st.lists(BAD_NUMBERS, min_size=3, max_size=3), st.lists(BAD_NUMBERS, max_size=5),
                 BAD_NUMBERS))
def test_bad_numbers_in_channel_scale_give_a_decode_or_an_input_error(scale):
    image, reference = _scene()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = decode_image(image, reference, channel_scale=scale, method="fast", filters=_filters())
        except InputError:
            return
    assert np.all(np.isfinite(res.channel_scale) & (res.channel_scale > 0))
    assert np.isfinite(res.colour).all() and res.n_spots > 0


def test_the_base_cases_are_valid():
    """The unedited calibration and channel scale work (so the properties above test the edits)."""
    _check_valid(Calibration.from_dict(_base()))
    image, reference = _scene()
    assert decode_image(image, reference, channel_scale=[1.0, 2.0, 0.5], method="fast").n_spots > 10


@pytest.mark.parametrize("key, index, value", [("K", (0, 0), 0.0), ("K", (2, 2), 2.0), ("distortion", (0,), 1e10),
                                               ("image_size_px", (0,), 95.5), ("centre_wavelength_nm", (0,), -1.0),
                                               ("projector_centre_mm", (2,), 1e9)])
def test_each_bound_is_an_input_error_naming_the_field(key, index, value):
    d = _base()
    node = d[key]
    for i in index[:-1]:
        node = node[i]
    node[index[-1]] = value
    with pytest.raises(InputError, match=f"^calib.json: {key}"):
        Calibration.from_dict(d, where="calib.json")
