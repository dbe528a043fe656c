"""The camera's depth of field (slsim.optics defocus) against independent references: the blur-disc radius
against a thin lens traced by hand (with axial colour as a change of the lens's power), the image of a
point against Mitsuba's own thin-lens camera, the disc mixture's second moment and energy, the scatter
keeping each point's own disc, and the frame pipeline passing each pixel's depth truth."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import slsim  # noqa: F401  (before drjit)
from slsim.optics import (DEFOCUS_FIELDS, OpticsConfig, apply_optics, defocus_plane, defocus_radius_px,
                          defocus_weights, disc_kernel, load_camera_optics)
from tests.conftest import image_moments

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("wavelength_nm", [450.0, 550.0, 700.0])
@pytest.mark.parametrize("depth_mm", [20.0, 50.0, 85.0, 100.0, 115.0, 400.0])
def test_blur_disc_radius_is_the_thin_lens_marginal_ray(depth_mm, wavelength_nm):
    """A thin lens traced by hand: focal length F(lambda) with power 1/F + k_ax (lambda - lambda_ax) (axial
    colour), the sensor at the image distance v_f of the focus distance at lambda_ax, which is the
    pinhole-equivalent focal length f_px x pitch; the pupil's diameter D = v_f / N (working f-number).
    The marginal ray from an axial point at z through the pupil's edge meets the sensor at the disc's radius."""
    f_px, pitch_um, n, d_f, k_ax = 886.8, 4.65, 5.6, 100.0, 2e-5  # k_ax: a singlet-sized axial colour
    optics = OpticsConfig(defocus=True, f_number=n, focus_distance_mm=d_f, axial_ca_per_nm=k_ax)
    v_f = f_px * pitch_um * 1e-3                                          # mm
    power = 1 / d_f + 1 / v_f + k_ax * (wavelength_nm - optics.axial_ca_reference_nm)  # 1/F(lambda), 1/mm
    v_z = 1 / (power - 1 / depth_mm)                                      # where the point's image forms
    edge_height_mm = (v_f / n / 2) * (1 - v_f / v_z)                      # the marginal ray at the sensor
    expected_px = abs(edge_height_mm) / (pitch_um * 1e-3)
    got = defocus_radius_px(optics, np.array([depth_mm]), wavelength_nm, f_px, pitch_um)[0]
    assert got == pytest.approx(expected_px, rel=1e-9, abs=1e-9)  # the same geometry: rounding only


def test_defocus_off_nan_depth_and_the_record():
    assert np.all(defocus_radius_px(OpticsConfig(), np.array([20.0, 300.0]), 550.0, 886.8, 4.65) == 0)
    on = OpticsConfig(defocus=True)
    assert defocus_radius_px(on, np.array([np.nan]), 550.0, 886.8, 4.65)[0] == 0  # no surface: nothing to spread
    # the defocus fields are in a record only when it is on: records made before them read and digest alike
    assert not set(DEFOCUS_FIELDS) & set(OpticsConfig(blur=True).to_dict())
    assert set(DEFOCUS_FIELDS) <= set(load_camera_optics("icx204_rigid_endoscope").to_dict())
    with pytest.raises(ValueError, match="depth_mm"):
        apply_optics(np.zeros((8, 8, 1), np.float32), on, band_wavelength_nm=np.array([550.0]),
                     principal_point_px=(4.0, 4.0), focal_px=100.0, pixel_pitch_um=4.65)
    from slio.validate import ConfigError
    with pytest.raises(ConfigError, match="optics.focus_distance_mm"):
        OpticsConfig(focus_distance_mm=0.0)
    # every pixel in focus, or no surface at all: the image passes unchanged (radius 0 everywhere)
    image = np.random.default_rng(2).random((8, 8, 1), dtype=np.float32)
    for depth in (np.full((8, 8), on.focus_distance_mm), np.full((8, 8), np.nan)):
        out = apply_optics(image, on, band_wavelength_nm=np.array([on.axial_ca_reference_nm]),
                           principal_point_px=(4.0, 4.0), focal_px=100.0, pixel_pitch_um=4.65, depth_mm=depth)
        assert np.array_equal(out, image)


@pytest.mark.parametrize("radius_px", [3.0, 3.7, 9.0])
def test_disc_kernel_is_the_pixel_coverage_of_a_disc(radius_px):
    k = disc_kernel(radius_px).astype(np.float64)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(k, k.T, atol=1e-7)        # symmetric under the square's symmetries
    np.testing.assert_allclose(k, k[::-1], atol=1e-7)
    _, centre, var_u, _ = image_moments(k)
    # the disc (variance r^2 / 4 per axis) convolved with the pixel (1/12), sampled at the pixel centres:
    # within 2 % from r = 3 px (1.1 % at 3 px, 0.1 % at 7 px); narrower discs depart from it (+3.4 % at
    # 2 px, +18 % at 1 px: the coverage function is sampled too coarsely), which is why defocus_weights
    # interpolates on the kernels' measured variances
    assert var_u == pytest.approx(radius_px ** 2 / 4 + 1 / 12, rel=0.02)
    # its support: the area of the disc, pi r^2, in pixels, to the subsampling's resolution
    assert (k > 0).sum() >= np.pi * radius_px ** 2 * 0.9


@pytest.mark.parametrize("radius_px", [0.2, 0.6, 1.2, 2.7, 5.55, 14.0])
def test_a_points_image_gets_its_discs_variance_and_keeps_its_energy(radius_px):
    image = np.zeros((72, 72), np.float32)
    image[36, 36] = 1.0
    out = defocus_plane(image, defocus_weights(np.full(image.shape, radius_px)))
    total, (cu, cv), var_u, var_v = image_moments(out)
    assert total == pytest.approx(1.0, abs=1e-5)                # the weights sum to 1; float32 sums
    assert (cu, cv) == pytest.approx((36.0, 36.0), abs=1e-5)    # symmetric discs: the centroid stays
    # the mixture of the two discs about R is interpolated on their measured variances: R^2 / 4 to float32
    assert var_u == pytest.approx(radius_px ** 2 / 4, rel=1e-4, abs=1e-6)
    assert var_v == pytest.approx(radius_px ** 2 / 4, rel=1e-4, abs=1e-6)


def test_defocus_is_a_scatter_each_point_spreads_by_its_own_depth():
    """A defocused point beside in-focus surface keeps its whole disc (a gather would cut it to the
    neighbours' blur), and an in-focus point beside a defocused surface stays a point."""
    image = np.zeros((64, 64), np.float32)
    image[20, 20] = image[44, 44] = 1.0
    radius = np.zeros(image.shape)
    radius[20, 20] = 4.0            # only this pixel is out of focus
    radius[34:54, 34:54] = 6.0      # all around the other point, but not the point itself
    radius[44, 44] = 0.0
    out = defocus_plane(image, defocus_weights(radius))
    near, far = out[:32, :32], out[32:, 32:]
    assert image_moments(near)[2] == pytest.approx(4.0 ** 2 / 4, rel=1e-4)
    assert far[12, 12] == pytest.approx(1.0, abs=1e-6) and far.sum() == pytest.approx(1.0, abs=1e-5)


def test_a_point_matches_mitsubas_thin_lens_camera(variant):
    """Mitsuba's ``thinlens`` sensor (aperture sampling, its own code) images a small emitting sphere at
    z = 20 mm with the focus at 100 mm; the ``perspective`` (pinhole) image of the same sphere through
    our defocus must match it: the variance added per axis is R^2 / 4 and the radial profiles agree."""
    import mitsuba as mi

    size, fov_deg, pitch_um, n, z_mm, d_f = 96, 60.0, 20.0, 1.0, 20.0, 100.0  # a coarse sensor: R ~ 2.8 px
    f_px = size / 2 / np.tan(np.radians(fov_deg / 2))
    pupil_radius_mm = f_px * pitch_um * 1e-3 / (2 * n)   # D / 2, D = v / N with v = f_px pitch

    def render(sensor: dict, spp: int) -> np.ndarray:
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "path", "max_depth": 1},
            "sensor": {**sensor, "fov": fov_deg, "fov_axis": "x",
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                                "pixel_format": "luminance"},
                       "sampler": {"type": "independent", "sample_count": spp, "seed": 3}},
            "light": {"type": "sphere", "center": [0.0, 0.0, z_mm], "radius": 0.3,
                      "emitter": {"type": "area", "radiance": {"type": "uniform", "value": 1.0}}}})
        return np.array(mi.render(scene), dtype=np.float64)[..., 0]

    pinhole = render({"type": "perspective"}, 4096)
    thin = render({"type": "thinlens", "aperture_radius": pupil_radius_mm, "focus_distance": d_f}, 4096)
    optics = OpticsConfig(defocus=True, f_number=n, focus_distance_mm=d_f)
    ours = apply_optics(pinhole.astype(np.float32)[..., None], optics, band_wavelength_nm=np.array([550.0]),
                        principal_point_px=(size / 2 - 0.5, size / 2 - 0.5), focal_px=f_px, pixel_pitch_um=pitch_um,
                        depth_mm=np.full((size, size), z_mm))[..., 0].astype(np.float64)
    radius_px = pupil_radius_mm * f_px * abs(1 / z_mm - 1 / d_f)
    assert 2.5 < radius_px < 3.0
    _, _, var_pin, _ = image_moments(pinhole)
    total_thin, _, var_thin, _ = image_moments(thin)
    total_ours, _, var_ours, _ = image_moments(ours)
    assert total_ours == pytest.approx(pinhole.sum(), rel=1e-5)             # energy kept
    # Mitsuba's too: 4096 spp, its totals scatter by ~1.2 % between seeds (measured over seeds 3, 4)
    assert total_thin == pytest.approx(pinhole.sum(), rel=0.04)
    # the variance Mitsuba's aperture adds, against the disc's R^2 / 4 = 1.9 px^2 (its noise a few %)
    assert var_thin - var_pin == pytest.approx(radius_px ** 2 / 4, rel=0.06)
    assert var_ours - var_pin == pytest.approx(radius_px ** 2 / 4, rel=0.01)
    # radial profiles (1 px rings about the centre), against the peak: within 6 % of it at every radius
    # (measured 3.1 %, 3.8 % at R = 1.6 px: the mixture of two discs about R; Monte Carlo noise of the
    # centre ring's 4 pixels at 4096 spp ~1.5 %)
    v, u = np.mgrid[0:size, 0:size]
    ring = np.floor(np.hypot(u - (size / 2 - 0.5), v - (size / 2 - 0.5))).astype(int).ravel()
    profile = [np.bincount(ring, weights=img.ravel(), minlength=12)[:12] / np.bincount(ring, minlength=12)[:12]
               for img in (thin, ours)]
    assert np.max(np.abs(profile[0] - profile[1])) < 0.06 * profile[0].max()


def test_the_pipeline_defocuses_each_pixel_by_its_depth_truth():
    """make_frame with defocus = apply_optics on the same render without it, at the frame's depth truth
    (the render's samples do not depend on the optics: the same seed gives the same image before them)."""
    from slsim.pipeline import make_frame
    from slsim.settings import RenderSettings
    from slsim.spec import frame_spec

    scene = REPO / "scenes" / "plane.toml"
    plain = frame_spec(scene, camera="ms8", width_px=160, height_px=120, render=RenderSettings(spp=2, seed=5))
    optics = OpticsConfig(defocus=True, focus_distance_mm=40.0, axial_ca_per_nm=2e-5)
    blurred = make_frame(replace(plain, optics=optics))
    sharp = make_frame(plain)
    expected = apply_optics(sharp.image, optics, band_wavelength_nm=np.arange(440.0, 721.0, 40.0),
                            principal_point_px=(float(plain.camera.K[0, 2]), float(plain.camera.K[1, 2])),
                            focal_px=plain.camera.focal_px, pixel_pitch_um=plain.camera.pixel_pitch_um,
                            depth_mm=sharp.depth_mm)
    # the ms8 bands' response-weighted centres are their nominal centres to < 0.5 nm (test_optics): the
    # axial colour's radii then differ by < 1e-5 px, far inside float32's 1e-6 relative rounding of the sums
    np.testing.assert_allclose(blurred.image, expected, rtol=2e-4, atol=1e-6 * float(expected.max()))
    assert blurred.record["optics"]["defocus"] is True and blurred.record["optics"]["focus_distance_mm"] == 40.0
    assert not np.allclose(blurred.image, sharp.image, atol=1e-3 * float(sharp.image.max()))


def test_a_moving_scenes_bands_are_each_defocused_by_their_own_pass_depth(variant, projector, ms8):
    """A sequential (filter-wheel) stack of a breathing plane: band c is rendered with the plane at its
    own depth z(t_c), so its defocus is that pass's depth truth's, not the first pass's."""
    from slsim.pipeline import make_frame
    from slsim.scene import scene_from_dict
    from slsim.settings import RenderSettings
    from slsim.truth import pixel_truth
    from tests.conftest import SMALL_CAMERA, spec_of

    scene = scene_from_dict({
        "name": "breathing", "motion": {"amplitude_mm": [0.0, 0.0, 20.0], "period_s": 0.5},
        "shape": [{"type": "plane", "center_mm": [0.0, 0.0, 80.0], "normal": [0.0, 0.0, -1.0],
                   "size_mm": [400.0, 400.0], "albedo": 0.8}]}, source="breathing")
    plain = spec_of(scene, SMALL_CAMERA, ms8, RenderSettings(spp=2, seed=4), projector=projector)
    optics = OpticsConfig(defocus=True, focus_distance_mm=60.0)
    sharp, blurred = make_frame(plain), make_frame(replace(plain, optics=optics))
    depth = np.stack([pixel_truth(scene.at_time(t), SMALL_CAMERA, projector).depth_mm for t in sharp.band_time_s])
    assert np.ptp(np.nanmedian(depth, axis=(1, 2))) > 10  # the bands see the plane 10+ mm apart
    expected = apply_optics(sharp.image, optics, band_wavelength_nm=np.arange(440.0, 721.0, 40.0),
                            principal_point_px=(float(SMALL_CAMERA.K[0, 2]), float(SMALL_CAMERA.K[1, 2])),
                            focal_px=SMALL_CAMERA.focal_px, pixel_pitch_um=SMALL_CAMERA.pixel_pitch_um,
                            depth_mm=depth)
    # as in the static case: the same render, float32 sums (the ms8 centres within 0.5 nm of nominal do
    # not matter without axial colour)
    np.testing.assert_allclose(blurred.image, expected, rtol=2e-4, atol=1e-6 * float(expected.max()))
