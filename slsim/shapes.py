"""Procedural meshes of the scene library: plane slab, hollow checkerboard, heart, bowel, polyp, liver.

Pure numpy + trimesh (no Mitsuba). Every mesh is in the camera frame (x right, y down, z forward,
mm; the camera at the origin looks along +z) and, unless a docstring says otherwise, is closed
(watertight), consistently wound with outward normals and of positive volume, so that a medium can
be placed inside it. Random detail comes from ``numpy.random.default_rng(seed)``: the same arguments
give the same vertices.

Placement convention: ``center_mm`` is the centre of the surface the camera looks at (the front
face of a box; for the organs, the centre of the bounding box in x, y and its nearest point in z).
Defaults follow the paper's set-up: surface roughly perpendicular to the camera axis at ~100 mm, in
front of the projector (baseline 50 mm, toe-in 12.5 deg), whose spot pattern at z = 100 mm covers
x 6..48 mm, y -18..18 mm.
"""
from __future__ import annotations

import numpy as np
import trimesh

INK_OFFSET_MM = 0.01  # the checkerboard ink lies this far in front of the board (no coplanar faces)
BOW_EDGE_MM = 2.0      # a bowed board's triangles: the chord of a 0.5 mm bow over 2 mm sags < 1 um
MAX_BOW_FRACTION = 0.05  # a bow beyond 5 % of the half diagonal is no longer a board


# --- argument checks -------------------------------------------------------------------------------

def _number(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = np.nan
    if isinstance(value, bool) or not np.isfinite(number):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return number


def _vector(value, name: str, length: int) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        v = np.full(length + 1, np.nan)
    if v.shape != (length,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected {length} finite numbers, got {value!r}")
    return v


def _unit(value, name: str) -> np.ndarray:
    v = _vector(value, name, 3)
    norm = np.linalg.norm(v)
    if norm == 0:
        raise ValueError(f"{name}: expected a non-zero vector, got {value!r}")
    return v / norm


def _positive(value, name: str) -> float:
    number = _number(value, name)
    if number <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return number


def _non_negative(value, name: str) -> float:
    number = _number(value, name)
    if number < 0:
        raise ValueError(f"{name}: expected a number >= 0, got {value!r}")
    return number


def _positive_vector(value, name: str, length: int) -> np.ndarray:
    v = _vector(value, name, length)
    if np.any(v <= 0):
        raise ValueError(f"{name}: expected positive numbers, got {value!r}")
    return v


def _count(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


# --- building blocks -------------------------------------------------------------------------------

def rotation_matrix(rotate_deg) -> np.ndarray:
    """(3, 3) rotation by ``rotate_deg`` (3,) about the x, y, z axes, applied in that order: R = Rz Ry Rx."""
    ax, ay, az = np.radians(np.asarray(rotate_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def surface_frame(normal, rotation_deg: float = 0.0) -> np.ndarray:
    """(3, 3) columns e1, e2, n of a surface facing along unit ``normal``.

    e1, e2 span the surface; for a surface facing the camera (normal ~ -z) they are the image's
    right (+x) and down (+y) axes, turned by ``rotation_deg`` about the normal (clockwise in the
    image). (e1, e2, -n) is right-handed.
    """
    n = _unit(normal, "normal")
    helper = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    if helper[1]:
        e2 = helper - helper.dot(n) * n
        e2 /= np.linalg.norm(e2)
        e1 = np.cross(e2, -n)
    else:
        e1 = helper - helper.dot(n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(-n, e1)
    a = np.radians(rotation_deg)
    e1, e2 = np.cos(a) * e1 + np.sin(a) * e2, -np.sin(a) * e1 + np.cos(a) * e2
    return np.column_stack([e1, e2, n])


def _grid_faces(rows: int, cols: int, *, wrap: bool = False) -> np.ndarray:
    """Triangles of a rows x cols vertex grid (index r * cols + c), two per cell.

    Winding: with vertex position p(r, c), the face normal is along dp/dr x dp/dc.
    ``wrap`` closes the grid along c (a tube: column cols-1 joins column 0).
    """
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols if wrap else cols - 1), indexing="ij")
    a = r * cols + c
    b = r * cols + (c + 1) % cols
    d = a + cols
    e = b + cols
    return np.concatenate([np.stack([a, d, e], -1).reshape(-1, 3), np.stack([a, e, b], -1).reshape(-1, 3)])


def _strip_faces(ring_a: np.ndarray, ring_b: np.ndarray) -> np.ndarray:
    """Triangles joining two closed vertex loops of equal length (a quad strip)."""
    a, b = ring_a, np.roll(ring_a, -1)
    d, e = ring_b, np.roll(ring_b, -1)
    return np.concatenate([np.stack([a, d, e], -1), np.stack([a, e, b], -1)])


def _heightfield_box(*, frame: np.ndarray, origin_mm: np.ndarray, u_mm: np.ndarray, v_mm: np.ndarray,
                     height_mm: np.ndarray, thickness_mm: float) -> trimesh.Trimesh:
    """Closed box whose front face is the height field ``height_mm`` (V, U) along the frame's normal.

    Front vertex (j, i) = origin + u[i] e1 + v[j] e2 + height[j, i] n; the back face is flat at
    -thickness along n (a fan from its centre), the sides join the two outlines.
    """
    e1, e2, n = frame.T
    uu, vv = np.meshgrid(u_mm, v_mm)
    front = origin_mm + uu[..., None] * e1 + vv[..., None] * e2 + height_mm[..., None] * n
    rows, cols = uu.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    outline = np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])  # a closed loop
    back = front.reshape(-1, 3)[outline] - (height_mm.reshape(-1)[outline, None] + thickness_mm) * n
    back_centre = origin_mm + (u_mm.mean() * e1 + v_mm.mean() * e2) - thickness_mm * n
    n_front, n_out = rows * cols, len(outline)
    ring_back = n_front + np.arange(n_out)
    centre = n_front + n_out
    faces = np.concatenate([
        _grid_faces(rows, cols),                     # dp/dv x dp/du = e2 x e1 = +n: outward
        _strip_faces(ring_back, outline),
        np.stack([np.full(n_out, centre), ring_back, np.roll(ring_back, -1)], -1),
    ])
    return trimesh.Trimesh(np.concatenate([front.reshape(-1, 3), back, back_centre[None]]), faces, process=False)


def _smooth_noise(points: np.ndarray, *, rng: np.random.Generator, n_waves: int,
                  wavenumber: tuple[float, float], amplitude: float) -> np.ndarray:
    """(N,) sum of ``n_waves`` random plane waves cos(k.p + phase) at ``points`` (N, D), |k| in ``wavenumber``
    (rad per unit of ``points``), scaled so that its largest magnitude over ``points`` is ``amplitude``."""
    dim = points.shape[1]
    directions = rng.normal(size=(n_waves, dim))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    k = directions * rng.uniform(*wavenumber, size=(n_waves, 1))
    phase = rng.uniform(0, 2 * np.pi, size=n_waves)
    weight = rng.uniform(0.5, 1.0, size=n_waves)
    field = np.cos(points @ k.T + phase) @ weight
    peak = np.abs(field).max()
    return field * (amplitude / peak) if peak > 0 else field


def _place_front(vertices: np.ndarray, center_mm: np.ndarray) -> np.ndarray:
    """Translate so the bounding-box centre in x, y and the smallest z land on ``center_mm``."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    anchor = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return vertices + (center_mm - anchor)


# --- plane and calibration target ------------------------------------------------------------------

def slab(*, center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), size_mm=(240.0, 180.0),
         thickness_mm: float = 30.0, rotation_deg: float = 0.0) -> trimesh.Trimesh:
    """Closed box (12 faces) whose front face, centred at ``center_mm`` (3,) mm, has outward unit normal
    along ``normal`` (3,) (towards the camera, e.g. (0, 0, -1)); ``size_mm`` (width along e1, height
    along e2) of the front face, ``thickness_mm`` behind it; ``rotation_deg`` turns it about the normal
    (see :func:`surface_frame`). The default is the paper's white plane at 100 mm, larger than the view."""
    centre = _vector(center_mm, "center_mm", 3)
    frame = surface_frame(normal, rotation_deg)
    width, height = _positive_vector(size_mm, "size_mm", 2)
    thickness = _positive(thickness_mm, "thickness_mm")
    transform = np.eye(4)
    transform[:3, :3] = np.column_stack([frame[:, 0], frame[:, 1], -frame[:, 2]])  # proper rotation
    transform[:3, 3] = centre - frame[:, 2] * thickness / 2
    return trimesh.creation.box(extents=(width, height, thickness), transform=transform)


def _checkerboard_layout(squares, square_mm: float, border_mm: float, hollow_fraction: float):
    if np.ndim(squares) != 1 or len(squares) != 2:
        raise ValueError(f"squares: expected (cols, rows), got {squares!r}")
    cols, rows = (_count(s, "squares", 2) for s in squares)
    side = _positive(square_mm, "square_mm")
    _non_negative(border_mm, "border_mm")
    if not 0 < _number(hollow_fraction, "hollow_fraction") < 1:
        raise ValueError(f"hollow_fraction: expected 0 < value < 1, got {hollow_fraction!r}")
    return cols, rows, side


def board_bow_mm(u_mm, v_mm, *, bow_mm: float, half_diagonal_mm: float) -> np.ndarray:
    """Out-of-plane displacement of a bowed board, mm, along its outward normal at board coordinates
    (u, v) (mm from the front face's centre): the paraboloid bow (1 - (u^2 + v^2) / R^2), R the front
    face's half diagonal, so the centre stands ``bow_mm`` proud of the corners (negative: dished)."""
    return bow_mm * (1.0 - (np.square(u_mm) + np.square(v_mm)) / half_diagonal_mm ** 2)


def checkerboard(*, center_mm=(28.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), squares=(10, 7),
                 square_mm: float = 5.0, border_mm: float = 5.0, thickness_mm: float = 3.0,
                 hollow_fraction: float = 0.5, rotation_deg: float = 0.0,
                 bow_mm: float = 0.0) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The paper's "hollow" calibration checkerboard: ``(white_mesh, ink_mesh)``.

    ``squares`` (cols, rows) of side ``square_mm``, the square at the top-left (as the camera sees a
    board with ``rotation_deg`` 0) dark. Dark squares are only frames of width (1 - hollow_fraction) / 2
    * square_mm around a white hole of side hollow_fraction * square_mm, so projected spots stay visible
    while the X-corners stay detectable. ``white_mesh``: the closed board, a :func:`slab` of the squares
    plus ``border_mm`` of white margin, front face centred at ``center_mm`` with outward ``normal``.
    ``ink_mesh``: the frames as flat triangles (8 per frame) facing ``normal``, INK_OFFSET_MM in front of
    the board; not closed. ``bow_mm``: the board's unflatness, ``board_bow_mm`` (0: flat; otherwise the
    board is subdivided to BOW_EDGE_MM triangles and every vertex, ink included, moved along the normal).
    """
    cols, rows, side = _checkerboard_layout(squares, square_mm, border_mm, hollow_fraction)
    centre = _vector(center_mm, "center_mm", 3)
    frame = surface_frame(normal, rotation_deg)
    size = (cols * side + 2 * border_mm, rows * side + 2 * border_mm)
    half_diagonal = float(np.hypot(*size)) / 2
    bow = _number(bow_mm, "bow_mm")
    if not abs(bow) <= MAX_BOW_FRACTION * half_diagonal:
        raise ValueError(f"bow_mm: expected |bow| <= {MAX_BOW_FRACTION} x the board's half diagonal "
                         f"({MAX_BOW_FRACTION * half_diagonal:.2f} mm), got {bow_mm!r}")
    white = slab(center_mm=centre, normal=normal, size_mm=size, thickness_mm=thickness_mm, rotation_deg=rotation_deg)
    if bow != 0:
        white = white.subdivide_to_size(BOW_EDGE_MM)
        local = (white.vertices - centre) @ frame  # (u, v, along the normal)
        white = trimesh.Trimesh(white.vertices + board_bow_mm(local[:, 0], local[:, 1], bow_mm=bow,
                                                              half_diagonal_mm=half_diagonal)[:, None] * frame[:, 2],
                                white.faces, process=False)
    col, row = np.nonzero((np.add.outer(np.arange(cols), np.arange(rows)) % 2) == 0)
    u0 = (col - cols / 2) * side  # top-left corner of each dark square, board coordinates (mm)
    v0 = (row - rows / 2) * side
    outer = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * side
    inner = (outer - side / 2) * hollow_fraction + side / 2
    square = np.concatenate([outer, inner])  # 8 (u, v) corners of one frame, outer then inner loop
    uv = np.stack([u0, v0], -1)[:, None, :] + square[None]  # (S, 8, 2)
    lift = INK_OFFSET_MM + board_bow_mm(uv[..., 0:1], uv[..., 1:2], bow_mm=bow, half_diagonal_mm=half_diagonal)
    points = centre + lift * frame[:, 2] + uv[..., 0:1] * frame[:, 0] + uv[..., 1:2] * frame[:, 1]
    ring = np.arange(4)
    one = np.concatenate([np.stack([ring, (ring + 1) % 4, 4 + (ring + 1) % 4], -1),
                          np.stack([ring, 4 + (ring + 1) % 4, 4 + ring], -1)])  # e1 x e2 = -n: reversed below
    faces = (one[None] + 8 * np.arange(len(u0))[:, None, None]).reshape(-1, 3)[:, ::-1]
    ink = trimesh.Trimesh(points.reshape(-1, 3), faces, process=False)
    return white, ink


def checkerboard_corners_mm(*, center_mm=(28.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), squares=(10, 7),
                            square_mm: float = 5.0, border_mm: float = 5.0, thickness_mm: float = 3.0,
                            hollow_fraction: float = 0.5, rotation_deg: float = 0.0, bow_mm: float = 0.0) -> np.ndarray:
    """((cols-1) * (rows-1), 3) inner corners of :func:`checkerboard` (same arguments) on the ink, mm.

    Row-major from the corner of the top-left (dark) square, along e1 then e2: the order in which
    ``cv2.findChessboardCorners(image, (cols - 1, rows - 1))`` reports them (tests/test_shapes.py).
    With an even number of cols or rows (the default 10 x 7) OpenCV fixes the order by the dark
    corner square, so it holds at any in-plane rotation; an odd x odd board is symmetric under a
    half turn and the order holds only for |rotation_deg| < 45.
    """
    cols, rows, side = _checkerboard_layout(squares, square_mm, border_mm, hollow_fraction)
    _positive(thickness_mm, "thickness_mm")
    centre = _vector(center_mm, "center_mm", 3)
    e1, e2, n = surface_frame(normal, rotation_deg).T
    v, u = np.meshgrid((np.arange(1, rows) - rows / 2) * side, (np.arange(1, cols) - cols / 2) * side, indexing="ij")
    u, v = u.reshape(-1, 1), v.reshape(-1, 1)
    half_diagonal = float(np.hypot(cols * side + 2 * border_mm, rows * side + 2 * border_mm)) / 2
    lift = INK_OFFSET_MM + board_bow_mm(u, v, bow_mm=_number(bow_mm, "bow_mm"), half_diagonal_mm=half_diagonal)
    return centre + lift * n + u * e1 + v * e2


def checkerboard_pose(*, index: int, n_poses: int = 8, squares=(10, 7), square_mm: float = 5.0,
                      depth_range_mm=(80.0, 130.0), max_tilt_deg: float = 30.0, hfov_deg: float = 60.0,
                      aspect: float = 0.75, baseline_mm: float = 50.0, toe_in_deg: float = 12.5) -> dict:
    """Pose ``index`` of ``n_poses`` distinct calibration-board poses, as keyword arguments of :func:`checkerboard`.

    Pose i: front-face centre at depth z_i, evenly spaced over ``depth_range_mm``; the normal tilted
    from -z by 15 or 30 deg (alternating; ``max_tilt_deg`` is the larger) in the direction i x 137.5 deg
    (golden angle) about the camera x and y axes; an in-plane rotation of +-5 deg (alternating).
    The centre starts on the projector's axis (a probe at (``baseline_mm``, 0, 0) turned by
    ``toe_in_deg`` towards the camera axis), so that the spots fall on the board, and moves towards
    the camera axis until the squares plus one square of white margin lie inside the field of view of
    a pinhole camera (``hfov_deg`` horizontal, ``aspect`` = height / width). Returns
    {"center_mm": [x, y, z], "normal": [nx, ny, nz], "rotation_deg": r} (plain floats, TOML-ready).
    """
    n = _count(n_poses, "n_poses", 1)
    i = _count(index, "index", 0)
    if i >= n:
        raise ValueError(f"index: expected 0 <= index < n_poses ({n}), got {index!r}")
    near, far = _positive_vector(depth_range_mm, "depth_range_mm", 2)
    if far < near:
        raise ValueError(f"depth_range_mm: expected (near, far) with near <= far, got {depth_range_mm!r}")
    cols, rows, side = _checkerboard_layout(squares, square_mm, 0.0, 0.5)
    tilt = np.radians(_non_negative(max_tilt_deg, "max_tilt_deg")) * (0.5 if i % 2 == 0 else 1.0)
    azimuth = np.radians(137.5 * i)
    ax, ay = tilt * np.cos(azimuth), tilt * np.sin(azimuth)
    normal = np.array([np.sin(ay) * np.cos(ax), -np.sin(ax), -np.cos(ay) * np.cos(ax)])
    rotation = 5.0 if i % 2 == 0 else -5.0
    depth = near + (far - near) * (i / (n - 1) if n > 1 else 0.5)
    e1, e2, _ = surface_frame(normal, rotation).T
    half = np.array([cols / 2 + 1, rows / 2 + 1]) * side
    outline = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    limits = np.tan(np.radians(_positive(hfov_deg, "hfov_deg")) / 2) * np.array([1.0, _positive(aspect, "aspect")])
    x_axis = _number(baseline_mm, "baseline_mm") - depth * np.tan(np.radians(_number(toe_in_deg, "toe_in_deg")))
    for x in np.linspace(x_axis, 0.0, 200):
        centre = np.array([x, 0.0, depth])
        corners = centre + outline[:, :1] * e1 + outline[:, 1:] * e2
        if np.all(corners[:, 2] > 0) and np.all(np.abs(corners[:, :2] / corners[:, 2:]) <= limits):
            return {"center_mm": [float(v) for v in centre], "normal": [float(v) for v in normal],
                    "rotation_deg": rotation}
    raise ValueError(f"square_mm: a {cols} x {rows} board of {side} mm squares does not fit the "
                     f"{hfov_deg} deg field of view at {depth:.0f} mm (pose {i})")


def checkerboard_field_pose(*, index: int, n_poses: int = 8, squares=(10, 7), square_mm: float = 5.0,
                            depth_range_mm=(90.0, 120.0), max_tilt_deg: float = 30.0, hfov_deg: float = 60.0,
                            aspect: float = 0.75) -> dict:
    """Pose ``index`` of ``n_poses`` that push the board towards the edges of the field of view.

    The spot-carrying poses of :func:`checkerboard_pose` all lie on the projector's side of the image,
    which constrains the camera's principal point and distortion poorly; these poses (white-light
    images for the camera calibration) put the board in direction i x 360 / n_poses deg from the
    image centre, as far out as it fits (squares plus one square of margin), tilted by 15 deg away from
    or 30 deg towards the camera (alternating) about the axis perpendicular to that direction, at depths
    spread over
    ``depth_range_mm``. Returns {"center_mm", "normal", "rotation_deg"} as :func:`checkerboard_pose`.
    """
    n = _count(n_poses, "n_poses", 1)
    i = _count(index, "index", 0)
    if i >= n:
        raise ValueError(f"index: expected 0 <= index < n_poses ({n}), got {index!r}")
    near, far = _positive_vector(depth_range_mm, "depth_range_mm", 2)
    cols, rows, side = _checkerboard_layout(squares, square_mm, 0.0, 0.5)
    direction = 2 * np.pi * (i + 0.5) / n
    tilt = np.radians(_non_negative(max_tilt_deg, "max_tilt_deg")) * (0.5 if i % 2 == 0 else 1.0)
    # lean the board about the axis perpendicular to its offset: the 15 deg poses turn away from the
    # camera, the 30 deg poses towards it (seen nearly face-on), for a spread of view angles
    lean = 1.0 if i % 2 == 0 else -1.0
    normal = np.array([lean * np.sin(tilt) * np.cos(direction), lean * np.sin(tilt) * np.sin(direction),
                       -np.cos(tilt)])
    depth = near + (far - near) * (i / (n - 1) if n > 1 else 0.5)
    rotation = 5.0 if i % 2 == 0 else -5.0
    e1, e2, _ = surface_frame(normal, rotation).T
    half = np.array([cols / 2 + 1, rows / 2 + 1]) * side
    outline = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    limits = np.tan(np.radians(_positive(hfov_deg, "hfov_deg")) / 2) * np.array([1.0, _positive(aspect, "aspect")])
    for reach in np.linspace(1.0, 0.0, 200):
        centre = np.array([reach * limits[0] * depth * np.cos(direction),
                           reach * limits[1] * depth * np.sin(direction), depth])
        corners = centre + outline[:, :1] * e1 + outline[:, 1:] * e2
        if np.all(corners[:, 2] > 0) and np.all(np.abs(corners[:, :2] / corners[:, 2:]) <= limits):
            return {"center_mm": [float(v) for v in centre], "normal": [float(v) for v in normal],
                    "rotation_deg": rotation}
    raise ValueError(f"square_mm: a {cols} x {rows} board of {side} mm squares does not fit the "
                     f"{hfov_deg} deg field of view at {depth:.0f} mm (field pose {i})")


# --- tissue surfaces -------------------------------------------------------------------------------

def heart_phantom(*, center_mm=(25.0, 0.0, 100.0), size_mm: float = 90.0, axis_angle_deg: float = 40.0,
                  groove_depth_mm: float = 1.5, bump_mm: float = 1.5, seed: int = 0,
                  subdivisions: int = 6) -> trimesh.Trimesh:
    """Closed heart-like surface (ventricles), its broad anterior face towards the camera.

    An icosphere (``subdivisions``: 20 x 4^s faces; 6 gives 81920 faces, ~1 mm edges) mapped onto a
    slightly conical, asymmetric ellipsoid: base-apex length ``size_mm``, width 0.7 and depth
    (antero-posterior) 0.54 of it, wider at the base, the apex curving towards the left ventricle; then
    displaced along its normals by an anterior interventricular groove (``groove_depth_mm`` deep, ~5 mm
    wide, running obliquely from base to apex) and smooth random bumps (peak ``bump_mm``, wavelengths
    of 2-4 radii, from ``seed``). Curvature radii stay mostly > 10 mm. The long axis lies in the image plane,
    base up, apex turned ``axis_angle_deg`` from image-down towards +x (an anterior view); x, y of the
    bounding-box centre and the nearest z are at ``center_mm`` (3,) mm.
    """
    centre = _vector(center_mm, "center_mm", 3)
    size = _positive(size_mm, "size_mm")
    groove_depth = _non_negative(groove_depth_mm, "groove_depth_mm")
    bump = _non_negative(bump_mm, "bump_mm")
    sphere = trimesh.creation.icosphere(subdivisions=_count(subdivisions, "subdivisions", 1))
    pa, pl, pd = sphere.vertices.T  # lateral, long (base -1 .. apex +1), posterior
    girth = 1.0 - 0.18 * pl  # conical: the base wider than the apex
    local = size * np.column_stack([
        0.35 * girth * pa + 0.06 * ((pl + 1) / 2) ** 2,  # apex curving laterally
        0.5 * pl * (1 + 0.12 * pl),                     # monotonic in pl: blunt base, longer apex
        0.27 * girth * pd,
    ])
    shaped = trimesh.Trimesh(local, sphere.faces, process=False)
    azimuth = np.arctan2(pa, -pd)  # 0 on the anterior midline, around the long axis
    offset = np.angle(np.exp(1j * (azimuth - (0.35 + 0.25 * pl))))
    groove = groove_depth * (1 - pl**2) * np.exp(-0.5 * (offset / 0.2) ** 2)
    rng = np.random.default_rng(seed)
    bumps = _smooth_noise(sphere.vertices, rng=rng, n_waves=8, wavenumber=(1.5, 3.0), amplitude=bump)
    local = local + (bumps - groove)[:, None] * shaped.vertex_normals
    a = np.radians(axis_angle_deg)
    rotation = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return trimesh.Trimesh(_place_front(local @ rotation.T, centre), sphere.faces, process=False)


def liver_lobe(*, center_mm=(15.0, -5.0, 100.0), size_mm=(140.0, 90.0, 50.0), bump_mm: float = 1.0,
               seed: int = 0, subdivisions: int = 6) -> trimesh.Trimesh:
    """Closed liver-like lobe: a flattened wedge with a smooth convex anterior face and a sharp inferior edge.

    An icosphere (``subdivisions``) mapped onto a lobe ``size_mm`` = (width along x, height along y,
    largest front-to-back thickness) mm: thick superiorly (-y), thinning to 0.3 of it towards the sharp
    inferior edge (+y, edge radius ~1-2 mm) and towards +x; the anterior face bulges more than the
    posterior one and the lobe curves back ~12 mm at its lateral ends (convex towards the camera). Smooth
    random relief (peak ``bump_mm``, wavelengths 40-100 mm, from ``seed``) shifts the mid-surface and
    modulates the thickness by up to 10 %. x, y of the bounding-box centre and the nearest z are at
    ``center_mm`` (3,) mm.
    """
    centre = _vector(center_mm, "center_mm", 3)
    width, height, thickness = _positive_vector(size_mm, "size_mm", 3)
    bump = _non_negative(bump_mm, "bump_mm")
    sphere = trimesh.creation.icosphere(subdivisions=_count(subdivisions, "subdivisions", 1))
    px, py, pz = sphere.vertices.T
    x = px * width / np.ptp(px)
    y = py * height / np.ptp(py)

    def wedge(px, py):  # thickness profile: 1 superiorly, 0.3 at the inferior edge, thinner laterally
        return (1.0 - 0.35 * (1.0 + py)) * (1.0 - 0.15 * px)

    # largest of 2 * wedge * sqrt(1 - px^2 - py^2), the front-to-back thickness, on a fine grid
    gx, gy = np.meshgrid(np.linspace(-1, 1, 401), np.linspace(-1, 1, 401))
    half = thickness / (2 * np.max(wedge(gx, gy) * np.sqrt(np.clip(1 - gx**2 - gy**2, 0, None))))
    rng = np.random.default_rng(seed)
    plane = np.column_stack([x, y])
    relief = _smooth_noise(plane, rng=rng, n_waves=6, wavenumber=(2 * np.pi / 100, 2 * np.pi / 40), amplitude=bump)
    swell = 1.0 + _smooth_noise(plane, rng=rng, n_waves=4, wavenumber=(2 * np.pi / 100, 2 * np.pi / 40), amplitude=0.1)
    mid = 12.0 * (2 * x / width) ** 2 + 6.0 * (2 * y / height) ** 2 + relief  # curving away from the camera
    z = mid + half * wedge(px, py) * swell * (pz - 0.3 * pz**2)  # monotonic in pz: front stays in front
    return trimesh.Trimesh(_place_front(np.column_stack([x, y, z]), centre), sphere.faces, process=False)


def bowel_lumen(*, entrance_mm=(0.0, 0.0, 10.0), radius_mm: float = 20.0, length_mm: float = 190.0,
                wall_thickness_mm: float = 3.0, fold_depth_mm: float = 4.0, fold_spacing_mm: float = 25.0,
                fold_width_mm: float = 10.0, bend_deg: float = 60.0, bend_azimuth_deg: float = 180.0,
                bend_start_mm: float = 30.0, bend_length_mm: float = 100.0, seed: int = 0,
                axial_step_mm: float = 0.5, n_around: int = 128) -> trimesh.Trimesh:
    """Closed thick-walled tube: the large bowel seen from inside, with haustral folds.

    The centreline starts at ``entrance_mm`` (3,) mm along +z and runs ``length_mm``; between arc
    lengths ``bend_start_mm`` and + ``bend_length_mm`` its heading turns smoothly by ``bend_deg``
    towards the image direction ``bend_azimuth_deg`` (0 = +x, 90 = +y). The mucosa (inner surface,
    normals towards the axis) has radius ``radius_mm`` except at the folds: circumferential ridges
    every ``fold_spacing_mm`` (+-20 % jitter), a raised-cosine ``fold_width_mm`` wide, whose depth
    varies around the circumference between 0.3 and 1 x ``fold_depth_mm`` (crescents between three
    taeniae) and whose axial position wobbles by +-1.5 mm (``seed``). The outer surface is a smooth
    tube of radius ``radius_mm`` + ``wall_thickness_mm``; annuli close both ends. Resolution:
    ``axial_step_mm`` along the inner surface (the outer one uses 8x coarser rings), ``n_around``
    vertices per ring; the defaults give ~110k faces.
    """
    entrance = _vector(entrance_mm, "entrance_mm", 3)
    radius = _positive(radius_mm, "radius_mm")
    length = _positive(length_mm, "length_mm")
    wall = _positive(wall_thickness_mm, "wall_thickness_mm")
    spacing = _positive(fold_spacing_mm, "fold_spacing_mm")
    half_width = _positive(fold_width_mm, "fold_width_mm") / 2
    if not 0 <= _number(fold_depth_mm, "fold_depth_mm") < 0.8 * radius:
        raise ValueError(f"fold_depth_mm: expected 0 <= value < 0.8 radius_mm ({0.8 * radius}), got {fold_depth_mm!r}")
    bend_start = _non_negative(bend_start_mm, "bend_start_mm")
    bend = np.radians(_number(bend_deg, "bend_deg"))
    span = _positive(bend_length_mm, "bend_length_mm")
    if 1.5 * abs(bend) / span * (radius + wall) >= 0.5:  # smoothstep's peak curvature: the wall must not fold
        raise ValueError(f"bend_deg: {bend_deg} deg over bend_length_mm {span} bends sharper than the tube allows")
    step = _positive(axial_step_mm, "axial_step_mm")
    around = _count(n_around, "n_around", 8)

    s = np.linspace(0.0, length, int(np.ceil(length / step)) + 1)
    t = np.clip((s - bend_start) / span, 0.0, 1.0)
    heading = bend * t * t * (3 - 2 * t)
    az = np.radians(bend_azimuth_deg)
    sh, ch = np.sin(heading), np.cos(heading)
    tangent = np.column_stack([sh * np.cos(az), sh * np.sin(az), ch])
    normal = np.column_stack([ch * np.cos(az), ch * np.sin(az), -sh])
    binormal = np.broadcast_to([-np.sin(az), np.cos(az), 0.0], tangent.shape)
    steps = np.diff(s)[:, None] * (tangent[1:] + tangent[:-1]) / 2
    centre = entrance + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])

    theta = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    rng = np.random.default_rng(seed)
    n_folds = int(length // spacing)
    fold_s = spacing * (np.arange(1, n_folds + 1) + rng.uniform(-0.2, 0.2, n_folds))
    taenia = rng.uniform(0, 2 * np.pi, n_folds)
    wobble = rng.uniform(0, 2 * np.pi, n_folds)
    fold = np.zeros((len(s), around))
    for s_k, phi_k, psi_k in zip(fold_s, taenia, wobble, strict=True):
        distance = (s[:, None] - s_k - 1.5 * np.sin(theta + psi_k)) / half_width
        depth = fold_depth_mm * (0.3 + 0.35 * (1 - np.cos(3 * (theta - phi_k))))
        fold = np.maximum(fold, depth * np.where(np.abs(distance) < 1, (1 + np.cos(np.pi * distance)) / 2, 0.0))

    def rings(r, rows):  # (len(rows) * around, 3) vertices at radius r (len(rows), around)
        radial = (np.cos(theta)[None, :, None] * normal[rows, None, :]
                  + np.sin(theta)[None, :, None] * binormal[rows, None, :])
        return (centre[rows, None, :] + r[..., None] * radial).reshape(-1, 3)

    inner_rows = np.arange(len(s))
    outer_rows = np.unique(np.append(inner_rows[::8], inner_rows[-1]))
    inner = rings(radius - fold, inner_rows)
    outer = rings(np.full((len(outer_rows), around), radius + wall), outer_rows)
    n_in = len(inner)
    ring = np.arange(around)
    faces = np.concatenate([
        _grid_faces(len(inner_rows), around, wrap=True),                     # normals towards the axis
        n_in + _grid_faces(len(outer_rows), around, wrap=True)[:, ::-1],     # normals away from the axis
        _strip_faces(n_in + ring, ring),                                     # entrance annulus, facing back
        _strip_faces(n_in - around + ring, len(inner) + len(outer) - around + ring),  # far annulus
    ])
    return trimesh.Trimesh(np.concatenate([inner, outer]), faces, process=False)


def polyp_on_mucosa(*, center_mm=(0.0, 0.0, 100.0), normal=(0.0, 0.0, -1.0), size_mm=(130.0, 100.0),
                    thickness_mm: float = 20.0, polyp_offset_mm=(28.0, 0.0), polyp_radius_mm: float = 6.0,
                    polyp_height_mm: float = 2.5, irregularity: float = 0.15, undulation_mm: float = 0.5,
                    seed: int = 0, resolution_mm: float = 0.75) -> trimesh.Trimesh:
    """Closed mucosa slab whose front face carries a flat polyp (a smooth cap a few mm high).

    Front face ``size_mm`` (along e1, e2 of :func:`surface_frame`), centred at ``center_mm`` (3,) mm with
    outward ``normal`` (towards the camera), tessellated every ``resolution_mm``; ``thickness_mm``
    behind it. Height towards the camera = gentle random undulation (wavelengths 20-60 mm, peak
    ``undulation_mm``) + the polyp: a raised-cosine cap of height ``polyp_height_mm`` and base radius
    ``polyp_radius_mm``, centred ``polyp_offset_mm`` (e1, e2) from the face centre (the default puts
    it where the spot pattern falls), its outline made irregular by a smooth random warp of
    ``irregularity`` x radius. Random parts from ``seed``. Defaults: ~46k faces.
    """
    centre = _vector(center_mm, "center_mm", 3)
    frame = surface_frame(normal)
    width, height = _positive_vector(size_mm, "size_mm", 2)
    thickness = _positive(thickness_mm, "thickness_mm")
    offset = _vector(polyp_offset_mm, "polyp_offset_mm", 2)
    radius = _positive(polyp_radius_mm, "polyp_radius_mm")
    cap = _positive(polyp_height_mm, "polyp_height_mm")
    if not 0 <= _number(irregularity, "irregularity") < 0.5:
        raise ValueError(f"irregularity: expected 0 <= value < 0.5, got {irregularity!r}")
    if not 0 <= _number(undulation_mm, "undulation_mm") < thickness:
        raise ValueError(f"undulation_mm: expected 0 <= value < thickness_mm, got {undulation_mm!r}")
    if np.any(np.abs(offset) + 1.5 * radius > np.array([width, height]) / 2):
        raise ValueError(f"polyp_offset_mm: the polyp (radius {radius} mm) at {tuple(offset)} does not fit "
                         f"size_mm {(width, height)}")
    step = _positive(resolution_mm, "resolution_mm")
    u = np.linspace(-width / 2, width / 2, int(np.ceil(width / step)) + 1)
    v = np.linspace(-height / 2, height / 2, int(np.ceil(height / step)) + 1)
    uu, vv = np.meshgrid(u, v)
    plane = np.column_stack([uu.ravel(), vv.ravel()])
    rng = np.random.default_rng(seed)
    relief = _smooth_noise(plane, rng=rng, n_waves=6, wavenumber=(2 * np.pi / 60, 2 * np.pi / 20),
                           amplitude=undulation_mm)
    warp = np.column_stack([_smooth_noise(plane, rng=rng, n_waves=4, wavenumber=(np.pi / (2 * radius), np.pi / radius),
                                          amplitude=irregularity * radius) for _ in range(2)])
    rho = np.linalg.norm(plane - offset + warp, axis=1) / radius
    bump = cap * np.where(rho < 1, (1 + np.cos(np.pi * rho)) / 2, 0.0)
    return _heightfield_box(frame=frame, origin_mm=centre, u_mm=u, v_mm=v,
                            height_mm=(relief + bump).reshape(uu.shape), thickness_mm=thickness)
