"""Rendering physics: the Mitsuba image against an independent analytic model and the truth.

All renders are small (256 x 192 or less) with enough samples that noise is far below the
tolerances; full-size timing and noise figures live in benchmarks/render_noise.py.
"""
from __future__ import annotations

import colour
import numpy as np
import pytest

from slsim.grid import WAVELENGTH_GRID_NM, on_grid
from slsim.settings import RenderSettings
from slsim.truth import pixel_truth, spot_truth
from tests.conftest import SMALL_CAMERA, plane_scene


def _render(scene, camera, filter_set, projector, **settings):
    from slsim.render import render_image

    return render_image(scene, camera, filter_set, projector, RenderSettings(**settings))


def _analytic_plane_image(scene, camera, filter_set, projector, rows, cols, sub=8):
    """Direct-light radiance of a Lambertian plane, pixel-averaged over sub x sub points, in numpy.

    L_c = albedo / pi * weight(d) * cos(incidence) / r^2 * integral S_i F_c: the inverse-square and
    cosine laws written out, independent of Mitsuba. Returns (len(rows), C).
    """
    shape = scene.shapes[0]
    normal = shape.mesh.face_normals[0]
    point = shape.mesh.vertices[0]
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    du, dv = np.meshgrid(offsets, offsets)
    uv = np.column_stack([(cols[:, None] + du.ravel()).ravel(), (rows[:, None] + dv.ravel()).ravel()])
    rays = camera.pixel_rays(uv)
    p = rays * (np.dot(point, normal) / (rays @ normal))[:, None]
    to_point = p - scene.rig.centre_mm
    r = np.linalg.norm(to_point, axis=1)
    d = to_point / r[:, None]
    fibre, weight = projector.beam_weight_per_sr(d @ scene.rig.rotation)
    cos_incidence = np.abs(d @ normal)
    band = np.trapezoid(projector.fibre_spectra_w_per_nm[:, None, :] * filter_set.transmission[None],
                        WAVELENGTH_GRID_NM)
    L = shape.material.albedo / np.pi * (weight * cos_incidence / r**2)[:, None] * band[np.maximum(fibre, 0)]
    return L.reshape(len(rows), sub * sub, -1).mean(axis=1), cos_incidence


@pytest.fixture(scope="module")
def flat(variant, projector, ms8):
    scene = plane_scene()
    image = _render(scene, SMALL_CAMERA, ms8, projector, spp=64, seed=3)
    return scene, image, spot_truth(scene, SMALL_CAMERA, projector), pixel_truth(scene, SMALL_CAMERA, projector)


def test_spot_centroids_match_the_truth_projection(flat):
    scene, image, spots, pixels = flat
    intensity = image.sum(axis=2)
    v, u = np.mgrid[0:intensity.shape[0], 0:intensity.shape[1]]
    visible = np.flatnonzero(spots.status == 0)
    assert len(visible) == 127  # the whole pattern lands on the plane, inside the image
    errors = []
    for fibre in visible:
        m = pixels.label == fibre
        w = intensity[m]
        centroid = np.array([(u[m] * w).sum(), (v[m] * w).sum()]) / w.sum()
        errors.append(np.linalg.norm(centroid - spots.uv_px[fibre]))
    # the target: 0.1 px at high spp (noise and pixel integration of ~3 px-radius spots)
    assert max(errors) < 0.1, f"worst centroid error {max(errors):.3f} px"


def test_channel_responses_match_colour_science_integrals(flat, projector, ms8):
    scene, image, spots, pixels = flat
    grid = on_grid(ms8)  # as the renderer integrates them: linear on the 0.1 nm grid
    filters = colour.MultiSpectralDistributions(grid.transmission.T, grid.wavelength_nm, labels=list(grid.names))
    for fibre in np.flatnonzero(spots.status == 0):
        sd = colour.SpectralDistribution(projector.fibre_spectra_w_per_nm[fibre], WAVELENGTH_GRID_NM)
        products = [sd * colour.SpectralDistribution(filters.values[:, c], filters.wavelengths)
                    for c in range(ms8.n_channels)]
        expected = np.array([np.trapezoid(product.values, product.wavelengths) for product in products])
        got = image[pixels.label == fibre].sum(axis=0)
        expected, got = expected / expected.max(), got / got.max()
        # 1 % of the strongest channel (the bound); a fibre's band is flat inside a pixel
        np.testing.assert_allclose(got, expected, atol=0.01, err_msg=f"fibre {fibre}")


def test_irradiance_follows_cosine_over_range_squared(variant, projector, ms8):
    """A plane tilted by 40 deg away from the probe: rendered spot radiance equals the analytic cos(theta)/r^2 model."""
    scene = plane_scene(tilt_deg=-40.0)
    image = _render(scene, SMALL_CAMERA, ms8, projector, spp=64, seed=4)
    spots = spot_truth(scene, SMALL_CAMERA, projector)
    pixels = pixel_truth(scene, SMALL_CAMERA, projector)
    rows, cols = np.nonzero(pixels.label >= 0)
    analytic, cos_incidence = _analytic_plane_image(scene, SMALL_CAMERA, ms8, projector, rows, cols)
    labels = pixels.label[rows, cols]
    ratios = []
    for fibre in np.flatnonzero(spots.status == 0):
        m = labels == fibre
        ratios.append(image[rows[m], cols[m]].sum() / analytic[m].sum())
    ratios = np.array(ratios)
    # 1.5 % per spot (64 spp noise over ~30 pixels, float32 accumulation); 0.5 % on average
    np.testing.assert_allclose(ratios, 1.0, atol=0.015)
    assert abs(ratios.mean() - 1.0) < 0.005
    # the scene must be able to tell: incidence varies enough that dropping cos(theta) would fail
    assert cos_incidence.max() / cos_incidence.min() > 1.2


def test_same_seed_same_image_other_seed_other_noise(variant, projector, ms8):
    scene, camera = plane_scene(), SMALL_CAMERA
    a = _render(scene, camera, ms8, projector, spp=4, seed=11)
    b = _render(scene, camera, ms8, projector, spp=4, seed=11)
    c = _render(scene, camera, ms8, projector, spp=4, seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_fibre_estimator_is_unbiased_against_film_sampling(variant, projector):
    """Same scene, Mitsuba's own specfilm wavelength sampling: the same expected image."""
    from slsim.camera import CameraConfig
    from slio.filters import load_filter_set

    rgb = load_filter_set("rgb")
    camera = CameraConfig(width_px=96, height_px=72)
    scene = plane_scene()
    ours = _render(scene, camera, rgb, projector, spp=256, seed=5).sum(axis=(0, 1))
    film = _render(scene, camera, rgb, projector, spp=4096, seed=5, spectral_sampling="film").sum(axis=(0, 1))
    # film sampling is ~20x noisier; at 4096 spp its channel sums are good to ~1 %, so 3 % is safe
    np.testing.assert_allclose(ours, film, rtol=0.03)


def test_distorted_camera_spots_land_on_the_distorted_projection(variant, projector, ms8):
    """The renderer inverts Brown-Conrady per ray: centroids follow the truth's distorted projection."""
    from slsim.camera import CameraConfig

    camera = CameraConfig(width_px=256, height_px=192, distortion=(-0.28, 0.09, 1.2e-3, -8e-4, -0.012))
    scene = plane_scene()
    image = _render(scene, camera, ms8, projector, spp=64, seed=8).sum(axis=2)
    spots, pixels = spot_truth(scene, camera, projector), pixel_truth(scene, camera, projector)
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    errors = []
    for fibre in np.flatnonzero(spots.status == 0):
        m = pixels.label == fibre
        w = image[m]
        errors.append(np.hypot((u[m] * w).sum() / w.sum() - spots.uv_px[fibre, 0],
                               (v[m] * w).sum() / w.sum() - spots.uv_px[fibre, 1]))
    undistorted = CameraConfig(width_px=256, height_px=192).project(spots.hit_mm)
    shift = np.linalg.norm(undistorted - spots.uv_px, axis=1)
    assert shift.max() > 5  # the distortion moves the spots by pixels, so the test can tell
    # the same 0.1 px bound as without distortion (measured: 0.03 px)
    assert max(errors) < 0.1, f"worst centroid error {max(errors):.3f} px"
