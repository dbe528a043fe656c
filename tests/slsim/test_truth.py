"""Ground truth by ray casting: geometry checked against closed forms and OpenCV."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from slsim.camera import CameraConfig
from slsim.scene import scene_from_dict
from slsim.truth import SPOT_STATUS, pixel_truth, spot_truth, true_calibration
from tests.conftest import SMALL_CAMERA, plane_scene

# barrel distortion of a rigid endoscope, with some decentring: OpenCV order k1 k2 p1 p2 k3
ENDOSCOPE_DISTORTION = (-0.28, 0.09, 1.2e-3, -8e-4, -0.012)


@pytest.mark.parametrize("distortion", [(0.0,) * 5, ENDOSCOPE_DISTORTION])
def test_camera_projection_agrees_with_opencv(distortion):
    camera = CameraConfig(principal_offset_px=(3.25, -1.5), distortion=distortion)
    rng = np.random.default_rng(1)
    points = rng.uniform([-60, -40, 60], [60, 40, 200], size=(500, 3))
    ours = camera.project(points)
    cv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K, np.array(distortion))
    # 1e-6 px (the bound): both evaluate the same double-precision Brown-Conrady model
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-6)
    # the inverse (fixed-point undistortion) recovers the viewing rays
    np.testing.assert_allclose(camera.pixel_rays(ours), points / np.linalg.norm(points, axis=1, keepdims=True),
                               atol=1e-10)


def _undistort_definition(distortion, xy_d, iterations):
    """The fixed-point inverse as plain numpy (what slsim._camera_kernels compiles)."""
    k1, k2, p1, p2, k3 = distortion
    xd, yd = xy_d[:, 0], xy_d[:, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = ((xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x)) / s, (yd - p1 * (r2 + 2 * y * y) - 2 * p2 * x * y) / s)
    return np.column_stack([x, y])


def test_compiled_undistortion_is_the_fixed_point_iteration():
    from slsim.camera import UNDISTORT_ITERATIONS

    camera = CameraConfig(distortion=ENDOSCOPE_DISTORTION)
    xy_d = np.random.default_rng(3).uniform(-0.7, 0.7, (20_000, 2))
    # the same double operations in the same order: equal up to float64 rounding (exactly, with the
    # compiler's -ffp-contract=off; 1e-15 leaves room for another compiler's operation order)
    np.testing.assert_allclose(camera.undistort(xy_d), _undistort_definition(ENDOSCOPE_DISTORTION, xy_d,
                                                                             UNDISTORT_ITERATIONS), rtol=0, atol=1e-15)
    small = CameraConfig(width_px=16, height_px=12, distortion=ENDOSCOPE_DISTORTION)
    v, u = np.mgrid[0:12, 0:16]  # the cached rays are the pixel centres', row by row
    np.testing.assert_array_equal(small.pixel_centre_rays(), small.pixel_rays(np.column_stack([u.ravel(), v.ravel()])
                                                                              .astype(np.float64)))


def test_vignetting_is_cos4_of_the_chief_ray():
    camera = CameraConfig(width_px=64, height_px=48, vignetting_poly=(-0.1, 0.0))
    factor = camera.relative_illumination()
    uv = np.array([[0.0, 0.0], [31.5, 23.5]])  # a corner pixel and the image centre
    cos = camera.pixel_rays(uv)[:, 2]
    r2 = ((uv[:, 0] - camera.K[0, 2]) ** 2 + (uv[:, 1] - camera.K[1, 2]) ** 2) / camera.focal_px**2
    np.testing.assert_allclose([factor[0, 0], 1.0], cos**4 * (1 - 0.1 * r2), rtol=1e-6)
    assert factor.max() <= 1.0 and factor[0, 0] < 0.6  # 60 deg field: corners lose > 40 %


def test_spot_truth_on_a_plane_matches_closed_form(projector):
    scene = plane_scene(z_mm=100.0)
    spots = spot_truth(scene, SMALL_CAMERA, projector)
    centre = scene.rig.centre_mm
    directions = projector.beam_direction @ scene.rig.rotation.T
    t = (100.0 - centre[2]) / directions[:, 2]
    expected = centre + t[:, None] * directions
    # float64 refinement of the float32 ray cast: exact to rounding
    np.testing.assert_allclose(spots.hit_mm, expected, atol=1e-9)
    np.testing.assert_allclose(spots.range_mm, t)
    np.testing.assert_allclose(np.cos(np.radians(spots.incidence_deg)), directions[:, 2], atol=1e-12)
    assert np.all(spots.status == SPOT_STATUS.index("visible"))


def test_occlusion_and_outside_image_are_reported(projector):
    # a ball between camera and plane hides part of the pattern from the camera; the probe, 50 mm to
    # the side, still lights the plane behind it (parallax)
    centre, radius = np.array([20.0, 0.0, 70.0]), 6.0
    scene = scene_from_dict({"name": "occluder", "shape": [
        {"type": "plane", "center_mm": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0], "size_mm": [400.0, 400.0],
         "albedo": 0.8},
        {"type": "sphere", "center_mm": centre.tolist(), "radius_mm": radius, "albedo": 0.5}]}, source="t")
    spots = spot_truth(scene, SMALL_CAMERA, projector)
    occluded = spots.status == SPOT_STATUS.index("occluded")
    assert occluded.sum() >= 3
    # closed form: the camera ray to an occluded spot passes the ball's centre closer than its radius
    # (0.1 mm margin for the icosphere's facets), and to a visible spot on the plane it does not
    direction = spots.hit_mm / np.linalg.norm(spots.hit_mm, axis=1, keepdims=True)
    miss_distance = np.linalg.norm(np.cross(direction, centre), axis=1)
    on_plane = np.isclose(spots.hit_mm[:, 2], 100.0)
    assert np.all(miss_distance[occluded] < radius)
    assert np.all(miss_distance[on_plane & ~occluded] > radius - 0.1)
    narrow = CameraConfig(width_px=256, height_px=192, hfov_deg=30.0)
    outside = spot_truth(plane_scene(), narrow, projector).status == SPOT_STATUS.index("outside_image")
    assert outside.sum() > 10
    assert np.all(~narrow.in_image(narrow.project(spot_truth(plane_scene(), narrow, projector).hit_mm[outside])))


def test_pixel_truth_depth_normal_and_labels(projector):
    scene = plane_scene(z_mm=120.0)
    pixels = pixel_truth(scene, SMALL_CAMERA, projector)
    spots = spot_truth(scene, SMALL_CAMERA, projector)
    assert np.allclose(pixels.depth_mm, 120.0, atol=1e-3)  # float32 ray casting
    np.testing.assert_allclose(pixels.normal.reshape(-1, 3), np.broadcast_to([0.0, 0.0, -1.0], (pixels.label.size, 3)),
                               atol=1e-6)
    # the pixel containing each spot centre carries that spot's label
    u, v = np.round(spots.uv_px).astype(int).T
    np.testing.assert_array_equal(pixels.label[v, u], np.arange(127))
    # each spot's labelled area is about the beam footprint: pi R^2 at range, in pixels
    area_px = np.bincount(pixels.label[pixels.label >= 0], minlength=127)
    footprint_mm = projector.support_radius * spots.range_mm / np.cos(np.radians(spots.incidence_deg)) ** 0.5
    mm_per_px = 120.0 / SMALL_CAMERA.focal_px
    np.testing.assert_allclose(area_px, np.pi * (footprint_mm / mm_per_px) ** 2, rtol=0.35)


def test_true_calibration_rays_pass_through_the_spots(projector):
    scene = plane_scene()
    calib = true_calibration(SMALL_CAMERA, projector, scene)
    spots = spot_truth(scene, SMALL_CAMERA, projector)
    centre, rays = np.array(calib["projector_centre_mm"]), np.array(calib["ray_direction"])
    offset = spots.hit_mm - centre
    # each spot lies on its ray: the cross product of ray and offset vanishes
    np.testing.assert_allclose(np.linalg.norm(np.cross(rays, offset), axis=1), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.array(calib["K"]), SMALL_CAMERA.K)
    distorted = SMALL_CAMERA.__class__(width_px=256, height_px=192, distortion=ENDOSCOPE_DISTORTION)
    assert true_calibration(distorted, projector, scene)["distortion"] == list(ENDOSCOPE_DISTORTION)
