"""slsim.shapes: closed, well-wound meshes whose size parameters do what they say; the hollow
checkerboard is found by OpenCV with its corners where checkerboard_corners_mm puts them."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from slsim import shapes

CLOSED = {
    "slab": shapes.slab,
    "checkerboard": lambda **kw: shapes.checkerboard(**kw)[0],
    "heart_phantom": shapes.heart_phantom,
    "bowel_lumen": shapes.bowel_lumen,
    "polyp_on_mucosa": shapes.polyp_on_mucosa,
    "liver_lobe": shapes.liver_lobe,
}
SEEDED = ("heart_phantom", "bowel_lumen", "polyp_on_mucosa", "liver_lobe")


@pytest.fixture(scope="module")
def defaults():
    return {name: build() for name, build in CLOSED.items()}


@pytest.mark.parametrize("name", CLOSED)
def test_default_meshes_are_closed_outward_and_clean(defaults, name):
    mesh = defaults[name]
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals
    assert mesh.area_faces.min() > 1e-8  # no degenerate faces
    assert len(mesh.faces) < 200_000
    assert mesh.bounds[0, 2] > 0  # in front of the camera


@pytest.mark.parametrize("name", SEEDED)
def test_seed_is_reproducible(name):
    build = CLOSED[name]
    a, b, c = build(seed=3), build(seed=3), build(seed=4)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert np.abs(a.vertices - c.vertices).max() > 0.1


def _front_faces(mesh, normal):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    return mesh.face_normals @ n > 1 - 1e-9, n


def test_slab_front_face_is_centred_with_the_given_normal():
    centre, normal = np.array([10.0, -5.0, 120.0]), np.array([0.3, -0.2, -1.0])
    mesh = shapes.slab(center_mm=centre, normal=normal, size_mm=(60.0, 40.0), thickness_mm=8.0)
    front, n = _front_faces(mesh, normal)
    assert front.sum() == 2
    corners = np.unique(mesh.vertices[mesh.faces[front]].reshape(-1, 3), axis=0)
    np.testing.assert_allclose(corners.mean(axis=0), centre, atol=1e-9)
    np.testing.assert_allclose((corners - centre) @ n, 0.0, atol=1e-9)
    assert mesh.area_faces[front].sum() == pytest.approx(60.0 * 40.0)
    assert mesh.volume == pytest.approx(60.0 * 40.0 * 8.0)


def test_surface_frame_faces_the_camera_as_image_axes():
    e1, e2, n = shapes.surface_frame((0.0, 0.0, -2.0)).T
    np.testing.assert_allclose([e1, e2, n], [[1, 0, 0], [0, 1, 0], [0, 0, -1]], atol=1e-12)
    frame = shapes.surface_frame((0.2, 0.95, -0.1), 30.0)
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
    assert np.linalg.det(np.column_stack([frame[:, 0], frame[:, 1], -frame[:, 2]])) == pytest.approx(1.0)


def test_heart_nearest_point_and_length():
    mesh = shapes.heart_phantom()
    assert mesh.bounds[0, 2] == pytest.approx(100.0, abs=5.0)
    axis = np.array([np.sin(np.radians(40.0)), np.cos(np.radians(40.0)), 0.0])  # default axis_angle_deg
    assert np.ptp(mesh.vertices @ axis) == pytest.approx(90.0, rel=0.05)  # size_mm, up to the bumps


def test_liver_size_and_nearest_point():
    mesh = shapes.liver_lobe(center_mm=(0.0, 0.0, 90.0), size_mm=(120.0, 80.0, 40.0))
    np.testing.assert_allclose(mesh.extents[:2], [120.0, 80.0], rtol=1e-9)
    assert mesh.bounds[0, 2] == pytest.approx(90.0)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0)[:2], 0.0, atol=1e-9)


def test_polyp_apex_height():
    flat = shapes.polyp_on_mucosa(undulation_mm=0.0, polyp_height_mm=3.0)
    front, n = _front_faces(flat, (0.0, 0.0, -1.0))
    height = (flat.vertices - np.array([0.0, 0.0, 100.0])) @ n
    assert height.max() == pytest.approx(3.0, rel=0.05)
    apex = flat.vertices[np.argmax(height)]
    assert np.hypot(apex[0] - 28.0, apex[1]) < 6.0  # at polyp_offset_mm, within the radius
    # with the random undulation: same seed, two heights -> the cap alone differs
    low, high = (shapes.polyp_on_mucosa(polyp_height_mm=h, seed=5) for h in (1.0, 3.5))
    assert (low.vertices[:, 2] - high.vertices[:, 2]).max() == pytest.approx(2.5, rel=0.05)


def test_bowel_fold_depth_and_inner_normals():
    radius, wall = 20.0, 3.0
    mesh = shapes.bowel_lumen(radius_mm=radius, wall_thickness_mm=wall, fold_depth_mm=5.0, bend_deg=0.0)
    r = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1])
    inner = r < radius + wall / 2
    assert radius - r[inner].min() == pytest.approx(5.0, rel=0.10)
    assert np.median(r[inner]) == pytest.approx(radius)  # between folds
    assert mesh.bounds[0, 2] == pytest.approx(10.0) and mesh.bounds[1, 2] == pytest.approx(200.0)
    centres = mesh.triangles_center
    radial = np.column_stack([centres[:, :2], np.zeros(len(centres))])
    towards_axis = (mesh.face_normals * radial).sum(axis=1) < 0
    on_mucosa = np.hypot(centres[:, 0], centres[:, 1]) < radius + wall / 2
    ends = np.abs(mesh.face_normals[:, 2]) > 0.999
    assert towards_axis[on_mucosa & ~ends].mean() > 0.999  # the mucosa faces the lumen


def test_bowel_bend_turns_the_far_end():
    mesh = shapes.bowel_lumen(bend_deg=60.0, bend_azimuth_deg=180.0)
    far = mesh.vertices[np.argmax(mesh.vertices @ [-1.0, 0.0, 0.0])]
    assert far[0] < -40.0  # the tube turned towards -x
    loc, _, _ = mesh.ray.intersects_location([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], multiple_hits=False)
    assert 80.0 < loc[0, 2] < 150.0  # the camera axis meets the wall at the bend, near the working distance


# --- hollow checkerboard under a pinhole camera ---------------------------------------------------

WIDTH_PX, HEIGHT_PX = 640, 480


def _project(points_mm, fx):
    return points_mm[:, :2] / points_mm[:, 2:3] * fx + np.array([WIDTH_PX / 2, HEIGHT_PX / 2])


def _render_ink(ink, fx, supersample=4):
    """Ink triangles filled black on white, 4x supersampled then area-averaged (pixel centres at integers)."""
    image = np.full((HEIGHT_PX * supersample, WIDTH_PX * supersample), 255, np.uint8)
    fine = (_project(ink.vertices, fx) + 0.5) * supersample - 0.5
    triangles = np.round(fine[ink.faces] * 16).astype(np.int32)  # 4 fractional bits
    cv2.fillPoly(image, list(triangles), 0, lineType=cv2.LINE_8, shift=4)
    return cv2.resize(image, (WIDTH_PX, HEIGHT_PX), interpolation=cv2.INTER_AREA)


def _detect(pose, *, fx, hollow_fraction, squares=(10, 7)):
    kwargs = dict(pose, squares=squares, square_mm=5.0, hollow_fraction=hollow_fraction)
    _, ink = shapes.checkerboard(**kwargs)
    image = _render_ink(ink, fx)
    found, corners = cv2.findChessboardCorners(image, (squares[0] - 1, squares[1] - 1),
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert found, f"not detected: {kwargs}"
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), criteria).reshape(-1, 2)
    return corners, _project(shapes.checkerboard_corners_mm(**kwargs), fx)


FIXED_POSES = [
    dict(center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), rotation_deg=0.0),
    dict(center_mm=(5.0, -3.0, 110.0), normal=(0.3, 0.0, -1.0), rotation_deg=-10.0),
    dict(center_mm=(0.0, 0.0, 90.0), normal=(0.0, 0.4, -1.0), rotation_deg=30.0),
    dict(center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), rotation_deg=90.0),
    dict(center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), rotation_deg=180.0),  # even x odd: no ambiguity
]


@pytest.mark.parametrize("hollow_fraction", [0.5, 0.6])
@pytest.mark.parametrize("pose", FIXED_POSES)
def test_hollow_checkerboard_corner_order(pose, hollow_fraction):
    detected, expected = _detect(pose, fx=600.0, hollow_fraction=hollow_fraction)
    # 0.5 px: the 4x-supersampled fillPoly rendering biases cornerSubPix by ~0.2 px even for solid squares
    assert np.abs(detected - expected).max() < 0.5


@pytest.mark.parametrize("index", range(8))
def test_calibration_poses_are_seen_and_detected(index):
    fx = WIDTH_PX / 2 / np.tan(np.radians(30.0))  # the 60 deg field of view checkerboard_pose assumes
    pose = shapes.checkerboard_pose(index=index, n_poses=8)
    assert 80.0 <= pose["center_mm"][2] <= 130.0
    tilt = np.degrees(np.arccos(-pose["normal"][2]))
    assert 10.0 < tilt <= 31.0 and abs(pose["rotation_deg"]) <= 10.0
    detected, expected = _detect(pose, fx=fx, hollow_fraction=0.5)
    assert np.abs(detected - expected).max() < 0.5


def test_calibration_poses_are_distinct():
    poses = [shapes.checkerboard_pose(index=i, n_poses=8) for i in range(8)]
    normals = np.array([p["normal"] for p in poses])
    assert len({round(p["center_mm"][2], 3) for p in poses}) == 8
    assert np.min(np.linalg.norm(normals[:, None] - normals[None], axis=-1) + 10 * np.eye(8)) > 0.1


def test_checkerboard_ink_frames():
    hollow, side = 0.5, 5.0
    white, ink = shapes.checkerboard(center_mm=(0.0, 0.0, 100.0), squares=(10, 7), square_mm=side,
                                     hollow_fraction=hollow)
    n_dark = 35  # half of 10 x 7
    assert ink.area == pytest.approx(n_dark * side**2 * (1 - hollow**2))
    np.testing.assert_allclose(ink.face_normals @ [0.0, 0.0, -1.0], 1.0)
    np.testing.assert_allclose(ink.vertices[:, 2], 100.0 - shapes.INK_OFFSET_MM)
    assert white.bounds[0, 2] == pytest.approx(100.0)
    corners = shapes.checkerboard_corners_mm(center_mm=(0.0, 0.0, 100.0), squares=(10, 7), square_mm=side)
    assert corners.shape == (54, 3)
    np.testing.assert_allclose(corners[0, :2], [-4 * side, -2.5 * side])  # top-left inner corner
    np.testing.assert_allclose(corners[1, :2] - corners[0, :2], [side, 0.0])  # row-major along +x


def test_a_bowed_board_is_found_where_its_bowed_corners_project():
    """bow_mm (the realistic board's unflatness): OpenCV finds the corners where checkerboard_corners_mm
    puts the bowed ones, and not where the flat board's are; the ink stays on the bowed, closed board."""
    import trimesh

    pose = dict(center_mm=(5.0, -3.0, 100.0), normal=(0.3, 0.0, -1.0), rotation_deg=-10.0)
    bow = 1.5  # exaggerated (the realistic board's is 0.15 mm) so that it moves the corners by ~1-2 px
    detected, expected = _detect({**pose, "bow_mm": bow}, fx=600.0, hollow_fraction=0.5)
    _, flat = _detect(pose, fx=600.0, hollow_fraction=0.5)
    assert np.abs(detected - expected).max() < 0.5        # as for the flat board (0.5 px: the fillPoly bias)
    assert np.abs(detected - flat).max() > 1.0            # the bow is seen: the flat corners are off
    white, ink = shapes.checkerboard(**pose, bow_mm=bow)
    assert white.is_watertight
    # the ink lies INK_OFFSET_MM in front of the bowed board's front face (trimesh's own distance query;
    # the 2 mm triangles' chords sag < 1 um below the paraboloid)
    gap = trimesh.proximity.ProximityQuery(white).signed_distance(ink.vertices)
    np.testing.assert_allclose(np.abs(gap), shapes.INK_OFFSET_MM, atol=1e-3)
    normal = np.array(pose["normal"]) / np.linalg.norm(pose["normal"])
    proud = (white.vertices - np.array(pose["center_mm"])) @ normal
    assert proud.max() == pytest.approx(bow, abs=1e-9)   # the centre stands bow_mm proud of the corners


@pytest.mark.parametrize("build, kwargs, field", [
    (shapes.checkerboard, dict(bow_mm=5.0), "bow_mm"),
    (shapes.slab, dict(size_mm=(-1.0, 10.0)), "size_mm"),
    (shapes.slab, dict(thickness_mm=0.0), "thickness_mm"),
    (shapes.slab, dict(normal=(0.0, 0.0, 0.0)), "normal"),
    (shapes.checkerboard, dict(hollow_fraction=0.0), "hollow_fraction"),
    (shapes.checkerboard, dict(hollow_fraction=1.0), "hollow_fraction"),
    (shapes.checkerboard_corners_mm, dict(hollow_fraction=1.5), "hollow_fraction"),
    (shapes.checkerboard, dict(square_mm=-5.0), "square_mm"),
    (shapes.checkerboard, dict(squares=(1, 7)), "squares"),
    (shapes.checkerboard_pose, dict(index=8, n_poses=8), "index"),
    (shapes.heart_phantom, dict(size_mm=-90.0), "size_mm"),
    (shapes.heart_phantom, dict(subdivisions=0), "subdivisions"),
    (shapes.bowel_lumen, dict(radius_mm=-20.0), "radius_mm"),
    (shapes.bowel_lumen, dict(fold_depth_mm=30.0), "fold_depth_mm"),
    (shapes.bowel_lumen, dict(bend_deg=170.0, bend_length_mm=20.0), "bend_deg"),
    (shapes.polyp_on_mucosa, dict(polyp_height_mm=-2.0), "polyp_height_mm"),
    (shapes.polyp_on_mucosa, dict(normal=(0.0, 0.0, 0.0)), "normal"),
    (shapes.polyp_on_mucosa, dict(polyp_offset_mm=(80.0, 0.0)), "polyp_offset_mm"),
    (shapes.liver_lobe, dict(size_mm=(140.0, 0.0, 50.0)), "size_mm"),
])
def test_bad_arguments_name_the_argument(build, kwargs, field):
    with pytest.raises(ValueError, match=field):
        build(**kwargs)
