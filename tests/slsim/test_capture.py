"""Capture: the sequential 8-band stack under respiration, and the sensor stage inside a frame."""
from __future__ import annotations

import numpy as np
import pytest

from slsim.grid import WAVELENGTH_GRID_NM
from slsim.pipeline import make_frame
from slsim.scene import scene_from_dict
from slsim.settings import RenderSettings
from tests.conftest import SMALL_CAMERA, plane_scene, spec_of

AMPLITUDE_MM, PERIOD_S = 3.0, 0.5


def _breathing_plane():
    return scene_from_dict({
        "name": "breathing", "motion": {"amplitude_mm": [0.0, 0.0, AMPLITUDE_MM], "period_s": PERIOD_S},
        "shape": [{"type": "plane", "center_mm": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0],
                   "size_mm": [400.0, 400.0], "albedo": 0.8}]}, source="breathing")


@pytest.fixture(scope="module")
def stack(variant, projector, ms8):
    scene = _breathing_plane()
    return scene, make_frame(spec_of(scene, SMALL_CAMERA, ms8, RenderSettings(spp=32, seed=2), projector=projector))


def test_stack_frames_are_taken_at_30_fps(stack):
    _, frame = stack
    np.testing.assert_allclose(frame.band_time_s, np.arange(8) / 30.0)
    assert frame.band_spot_uv_px.shape == (8, 127, 2) and frame.band_label.shape == (8, 192, 256)


def test_truth_of_each_band_is_displaced_as_configured(stack, projector):
    scene, frame = stack
    # the plane breathes along the viewing axis: z(t) = 100 + A sin(2 pi t / T); each beam then meets
    # it at c + s d with s = (z - c_z) / d_z, so every spot slides along its epipolar line
    z = 100.0 + AMPLITUDE_MM * np.sin(2 * np.pi * frame.band_time_s / PERIOD_S)
    centre = scene.rig.centre_mm
    directions = projector.beam_direction @ scene.rig.rotation.T
    for band in range(8):
        hit = centre + ((z[band] - centre[2]) / directions[:, 2])[:, None] * directions
        np.testing.assert_allclose(frame.band_spot_uv_px[band], SMALL_CAMERA.project(hit), atol=1e-6)
    shift = np.linalg.norm(frame.band_spot_uv_px - frame.band_spot_uv_px[0], axis=2)
    assert shift.max() > 2  # the stack is misregistered by pixels


def test_each_band_image_shows_its_own_exposure(stack, projector, ms8):
    _, frame = stack
    response = np.trapezoid(projector.fibre_spectra_w_per_nm[:, None] * ms8.transmission[None], WAVELENGTH_GRID_NM)
    v, u = np.mgrid[0:192, 0:256]
    for band in range(8):
        strong = np.flatnonzero(response[:, band] >= 0.2 * response[:, band].max())
        image = frame.image[..., band]
        for fibre in strong:
            m = frame.band_label[band] == fibre
            w = image[m]
            centroid = np.array([(u[m] * w).sum(), (v[m] * w).sum()]) / w.sum()
            # 0.1 px as for a single exposure: each band is rendered with its own scene pose
            assert np.linalg.norm(centroid - frame.band_spot_uv_px[band, fibre]) < 0.1, (band, fibre)


def test_filter_wheel_stack_through_the_sensor(variant, projector, ms8):
    from slsim.sensor import load_sensor

    sensor = load_sensor("icx204_endoscope")
    frame = make_frame(spec_of(plane_scene(), SMALL_CAMERA, ms8, RenderSettings(spp=8, seed=3), projector=projector,
                               sensor=sensor))
    assert frame.raw_dn.shape == (192, 256, 8) and frame.raw_dn.dtype == np.uint16
    np.testing.assert_array_equal(frame.image_dn, frame.raw_dn)  # a filter wheel needs no demosaicing
    assert frame.exposure_s.shape == (8,) and np.all(frame.exposure_s <= sensor.exposure_max_s)
    # auto-exposure: each band's brightest pixel stays below saturation
    assert np.all(frame.raw_dn.reshape(-1, 8).max(axis=0) < sensor.saturation_dn)
    # the raw numbers are K x electrons + black level on average (spot cores, where shot noise is
    # small relative to the signal): 3 % covers the 1 % PRNU and shot noise over ~1000 pixels
    core = frame.image > 0.3 * frame.image.max(axis=(0, 1))
    signal = (frame.raw_dn.astype(np.float64) - sensor.black_level_dn) / sensor.system_gain_dn_per_e
    np.testing.assert_allclose([signal[..., b][core[..., b]].mean() for b in range(8)],
                               [frame.image[..., b][core[..., b]].mean() for b in range(8)], rtol=0.03)


def test_rgb_snapshot_through_the_bayer_sensor(variant, projector):
    from slsim.bayer import cfa_channel
    from slio.filters import load_filter_set
    from slsim.sensor import load_sensor

    sensor = load_sensor("icx204_endoscope")
    rgb = load_filter_set("rgb")
    frame = make_frame(spec_of(plane_scene(), SMALL_CAMERA, rgb, RenderSettings(spp=8, seed=4), projector=projector,
                               sensor=sensor))
    assert frame.raw_dn.shape == (192, 256) and frame.image_dn.shape == (192, 256, 3)
    assert frame.exposure_s.shape == (1,) and frame.band_time_s is None  # one snapshot
    # each photosite of the raw plane samples its own CFA channel's electrons
    channel = cfa_channel(192, 256)
    expected = np.take_along_axis(frame.image, channel[..., None].astype(np.intp), axis=2)[..., 0]
    bright = expected > 0.3 * expected.max()
    signal = (frame.raw_dn.astype(np.float64) - sensor.black_level_dn) / sensor.system_gain_dn_per_e
    assert signal[bright].mean() == pytest.approx(expected[bright].mean(), rel=0.03)
