"""The GRIN lens's pupil spherical aberration (issue 18, probe optics): beams that do not meet in one
point. Checked against closed forms (the aberration law, the nearest beam line by brute force, the
least-squares centre of an axially symmetric ray set) and the render against the numpy truth."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from slsim.projector import N_FIBRES, Projector, ProjectorConfig
from slsim.settings import RenderSettings
from slsim.truth import CENTRAL_MODEL_RANGE_MM, central_model, pixel_truth, spot_truth, true_calibration
from slio.validate import ConfigError
from tests.conftest import SMALL_CAMERA, plane_scene

ABERRATION_MM = 20.0  # the largest accepted: exaggerated, so that the shifts are well above the noise


@pytest.fixture(scope="module")
def aberrated() -> Projector:
    return Projector(ProjectorConfig(grin_pupil_aberration_mm=ABERRATION_MM))


def test_beam_origins_follow_the_aberration_law(aberrated):
    """z_i = a tan^2(theta_i) exactly (the centre beam at 0); an ideal lens is central, and its record
    (and so every digest of an older frame) has no aberration field."""
    tan2 = np.sum(aberrated.beam_tangent ** 2, axis=1)
    np.testing.assert_allclose(aberrated.beam_origin_z_mm, ABERRATION_MM * tan2, rtol=1e-15)
    assert aberrated.beam_origin_z_mm.min() == 0.0 and not aberrated.is_central
    ideal = Projector()
    assert ideal.is_central and not ideal.beam_origin_z_mm.any()
    assert "grin_pupil_aberration_mm" not in ideal.config.to_dict()
    record = aberrated.config.to_dict()
    assert record["grin_pupil_aberration_mm"] == ABERRATION_MM and ProjectorConfig(**record) == aberrated.config
    with pytest.raises(ConfigError, match="grin_pupil_aberration_mm"):
        ProjectorConfig(grin_pupil_aberration_mm=25.0)


def test_beam_of_points_is_the_nearest_beam_line(aberrated):
    """Points inside the beams at 30-150 mm: the fibre and rho beam_of_points gives are those of the beam
    whose axis (from its own origin) is angularly nearest, found by brute force over the 127 beams.
    Float64 arithmetic of the same quantities in another order: 1e-9 on rho."""
    rng = np.random.default_rng(11)
    fibre = rng.integers(0, N_FIBRES, 4000)
    radius = aberrated.support_radius * np.sqrt(rng.random(4000)) * 0.999
    angle = rng.random(4000) * 2 * np.pi
    tangent = aberrated.beam_tangent[fibre] + radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    depth = rng.uniform(30.0, 150.0, 4000)  # along the axis from the beam's origin
    local = np.column_stack([tangent * depth[:, None], depth + aberrated.beam_origin_z_mm[fibre]])
    found, rho = aberrated.beam_of_points(local)
    # brute force: each point's tangent seen from every beam's origin, offset from that beam's axis
    seen = local[:, None, :2] / (local[:, None, 2] - aberrated.beam_origin_z_mm[None, :])[..., None]
    offset = np.linalg.norm(seen - aberrated.beam_tangent[None], axis=2) / aberrated.support_radius
    np.testing.assert_array_equal(found, fibre)
    np.testing.assert_array_equal(np.argmin(offset, axis=1), fibre)
    np.testing.assert_allclose(rho, offset[np.arange(4000), fibre], atol=1e-9)


def test_the_central_model_is_the_least_squares_centre(aberrated):
    """For the axially symmetric hexagon of beams through (0, 0, z_i), the point nearest all axes lies on
    the axis at z = sum z_i sin^2(theta_i) / sum sin^2(theta_i) (minimising sum (z - z_i)^2 sin^2 theta_i);
    each model ray passes through its beam at CENTRAL_MODEL_RANGE_MM. An ideal lens's true calibration is
    the rig's centre and the beam directions, as before. Tolerances: float64 round-off of ~100 mm."""
    origins, directions = aberrated.beam_axes(np.zeros(3), np.eye(3))
    centre, model = central_model(origins, directions)
    sin2 = 1.0 - directions[:, 2] ** 2
    expected_z = np.sum(aberrated.beam_origin_z_mm * sin2) / np.sum(sin2)
    np.testing.assert_allclose(centre, [0.0, 0.0, expected_z], atol=1e-12)
    target = origins + CENTRAL_MODEL_RANGE_MM * directions
    miss = np.linalg.norm(np.cross(target - centre, model), axis=1)
    assert miss.max() < 1e-9
    # the model cannot hold every ray: a beam and its model ray cross at the reference range at the angle
    # phi with sin(phi) = (the centre's distance from the beam) / (the centre's distance from the crossing),
    # so 50 mm nearer they are 50 sin(phi) apart (exact geometry, so to round-off)
    near = origins + 50.0 * directions
    off = np.linalg.norm(np.cross(near - centre, model), axis=1)
    centre_from_beam = np.linalg.norm(np.cross(centre - origins, directions), axis=1)
    np.testing.assert_allclose(off, 50.0 * centre_from_beam / np.linalg.norm(target - centre, axis=1), atol=1e-12)
    assert off.max() > 0.02  # mm: the outer beams, (z_i - z_c) sin(theta) / 2 with z_i = a tan^2(theta)
    scene = plane_scene()
    ideal = Projector()
    cal = true_calibration(SMALL_CAMERA, ideal, scene)
    np.testing.assert_array_equal(cal["projector_centre_mm"], scene.rig.centre_mm)


def test_rendered_spots_follow_the_aberrated_axes(variant, aberrated, ms8):
    """The Mitsuba emitter (drjit) and the numpy truth agree on the aberrated beams: rendered spot
    centroids (a plane at 70 mm) lie within 0.1 px of the truth's projected axis hits (the tolerance of
    test_render's centroid test: noise and pixel integration), while the outer beams' hits move by
    > 0.3 px from where a central probe puts them."""
    from slsim.render import render_image

    scene = plane_scene(z_mm=70.0)
    image = render_image(scene, SMALL_CAMERA, ms8, aberrated, RenderSettings(spp=64, seed=3))
    spots, pixels = spot_truth(scene, SMALL_CAMERA, aberrated), pixel_truth(scene, SMALL_CAMERA, aberrated)
    central = spot_truth(scene, SMALL_CAMERA, replace(aberrated, config=replace(aberrated.config,
                                                                               grin_pupil_aberration_mm=0.0)))
    intensity = image.sum(axis=2)
    v, u = np.mgrid[0:intensity.shape[0], 0:intensity.shape[1]]
    errors, moved = [], []
    for fibre in np.flatnonzero(spots.status == 0):
        m = pixels.label == fibre
        if m.sum() < 20 or (m & ((u < 2) | (v < 2) | (u > u.max() - 2) | (v > v.max() - 2))).any():
            continue  # cut by the image edge
        w = intensity[m]
        centroid = np.array([(u[m] * w).sum(), (v[m] * w).sum()]) / w.sum()
        errors.append(np.linalg.norm(centroid - spots.uv_px[fibre]))
        moved.append(np.linalg.norm(spots.uv_px[fibre] - central.uv_px[fibre]))
    assert len(errors) > 40
    assert max(errors) < 0.1, f"worst centroid error {max(errors):.3f} px"
    assert max(moved) > 0.3, f"the aberration moves the spots by at most {max(moved):.3f} px"
