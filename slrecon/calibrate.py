"""Calibration of the SL system (paper Section 2.1): the camera from white-light checkerboard
images, then the projector's rays from the SL spots on the same board poses.

Camera (Zhang's method, OpenCV): per pose ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``
on the white-light image, then ``cv2.calibrateCamera`` with the 5-coefficient model (k1 k2 p1 p2
k3): K, distortion, per-pose board rotation/translation, RMS reprojection error overall and per
pose. A pose whose board is not found is skipped with a ``CalibrationWarning`` naming it; fewer
than ``CAMERA_MIN_POSES`` usable poses is a ``CalibrationInputError`` naming the poses.

Projector (the paper's inverse pinhole without distortion): at pose i the board plane is
{X : n_i . X = n_i . t_i} (n_i: the board's z axis R_i[:, 2], t_i: its origin, both camera frame,
from the camera calibration's extrinsics, which refine the paper's 4-corner homography over all
corners). Each identified spot (centroid uv px + fibre id) is undistorted (cv2.undistortPoints)
and its camera ray intersected with that plane: one 3-D point per fibre and pose. Per fibre a 3-D
line is fitted through its points (total least squares: centroid + principal axis); the point
nearest to all lines starts the centre, and ``scipy.optimize.least_squares`` then fits one common
centre C and a unit direction d_f per fibre by minimising the perpendicular distances of all
points to their rays C + t d_f. A fibre's farthest point, when farther than
``max_point_residual_mm`` from its ray (a misidentified spot lands about one spot spacing, ~3 mm,
away; a spot cut by the board's ink frames shifts its centroid by a few tenths of a mm), is dropped
and the fit repeated (``max_rounds``).
Fibres seen on fewer than ``min_poses`` poses, or whose points spread less than ``min_span_mm``
along the line, get no ray: they are listed in ``ProjectorCalibration.uncalibrated_fibres`` and
in a warning, never invented.

Frames on disk (``calibrate_frames``, ``slrecon calibrate``): each target is one board pose,
either

* one slsim frame directory (``slsim render --white-image``) whose ``arrays.npz`` holds the
  white-light image as ``white_image_dn`` (H, W, C) uint16 (the camera's output; the record's
  ``sensor.black_level_dn`` is subtracted) or ``white_image`` (H, W, C) float (noise-free), beside
  the SL image (``image_dn`` / ``image``); or
* a directory holding two frame directories, ``white/`` (its ``image_dn`` / ``image`` is the
  white-light picture) and, optionally, ``sl/`` (the SL picture of the same pose).

A pose with a white-light image but no SL image serves the camera calibration only. The board is
``--board COLSxROWS --square-mm S`` or, when not given, the frame's ``frame.json`` key ``target``:
``{"type": "checkerboard", "inner_corners": [cols, rows], "square_mm": s, "hollow_fraction": h}``
(h optional, default 0), else the ``checkerboard`` shape of the frame's scene record. The spots come from
the decoder (``slrecon.decode.decode_frame``: its reference pattern and epipolar test need a prior
calibration, the paper's manually identified reference image; by default the frame's own
``calibration``, which in slsim frames is the truth; its reference plane is put at the board's
depth on the camera axis) or, with ``truth_correspondences``, from the frame's truth (visible
fibres' ``spot_u_px``, ``spot_v_px``: the paper's "manual decoding").
"""
from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from slrecon.decode import decode_frame
from slio.errors import InputError
from slrecon.geometry import Calibration, load_calibration
from slrecon.inputs import FrameFormatError, calibration_from_meta, read_frame
from slrecon.reference import DEFAULT_PLANE_Z_MM

__all__ = ["CAMERA_MIN_POSES", "Checkerboard", "CameraCalibrationOptions", "BoardPose", "CameraCalibration",
           "ProjectorCalibrationOptions", "PoseSpots", "ProjectorCalibration", "CalibrationWarning",
           "CalibrationInputError", "find_board_corners", "calibrate_camera", "calibrate_camera_from_corners",
           "back_project_to_plane", "fit_line_tls", "calibrate_projector", "calibration_from_results",
           "truth_calibration", "board_from_meta", "calibrate_frames"]

#: Fewest usable board poses for the camera: Zhang's closed form needs >= 3 views of a plane for
#: the 5 intrinsic unknowns (2 constraints per view); OpenCV fixes the skew, but the 5 distortion
#: coefficients need the redundancy too. 6 or more are advisable (the acceptance uses >= 6).
CAMERA_MIN_POSES = 3


class CalibrationWarning(UserWarning):
    """A pose or fibre that calibration had to leave out (the message names it)."""


class CalibrationInputError(InputError):
    """Inputs calibration cannot work with (too few poses or fibres, a bad board); names them."""


@dataclass(frozen=True)
class Checkerboard:
    """A planar checkerboard: ``inner_corners`` (cols, rows) inner corners, squares ``square_mm`` wide.
    hollow_fraction : the paper's "hollow" board, whose dark squares are frames around a white hole of
    side hollow_fraction x square (0: solid squares); it bounds the corner refinement window.
    Board frame: corner (i, j) (column i, row j) at (i s, j s, 0) mm, the order findChessboardCorners uses."""

    inner_corners: tuple[int, int]
    square_mm: float
    hollow_fraction: float = 0.0

    def __post_init__(self):
        cols, rows = self.inner_corners
        if not (int(cols) == cols and int(rows) == rows and cols >= 2 and rows >= 2):
            raise CalibrationInputError(f"board: inner_corners: expected two integers >= 2, got {self.inner_corners}")
        if cols == rows:
            raise CalibrationInputError(f"board: inner_corners: {cols}x{rows} is square, so its orientation is "
                                        f"ambiguous; use a board with unequal column and row counts")
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise CalibrationInputError(f"board: square_mm: expected a positive size, got {self.square_mm}")
        if not 0 <= self.hollow_fraction < 1:
            raise CalibrationInputError(f"board: hollow_fraction: expected 0 <= value < 1, got {self.hollow_fraction}")
        object.__setattr__(self, "inner_corners", (int(cols), int(rows)))

    @property
    def object_points_mm(self) -> np.ndarray:
        """(cols x rows, 3) corner positions in the board frame, row by row."""
        cols, rows = self.inner_corners
        j, i = np.mgrid[0:rows, 0:cols]
        return np.column_stack([i.ravel(), j.ravel(), np.zeros(i.size)]) * float(self.square_mm)


@dataclass(frozen=True)
class CameraCalibrationOptions:
    """min_poses : fewest usable poses (>= CAMERA_MIN_POSES). fix_k3 : hold k3 at 0 (for few poses or a
    narrow field, where k3 is poorly determined). zero_tangent : hold p1 = p2 = 0, for a lens without
    decentering (a rigid endoscope's rod lenses are centred): the tangential terms trade off against
    the principal point, and on slsim's 16-pose set freeing them moved it by 0.8 px instead of 0.2 px.
    subpix_half_window_px : cornerSubPix half window
    (None: 0.8 x the width of the dark squares' frame, i.e. 0.4 (1 - hollow_fraction) x the smallest
    corner spacing in the image, clipped to 2-10 px, so the window reaches neither a neighbouring
    corner nor the edges of a hollow square's hole, which would bias the refinement)."""

    min_poses: int = CAMERA_MIN_POSES
    fix_k3: bool = False
    zero_tangent: bool = False
    subpix_half_window_px: int | None = None

    def __post_init__(self):
        if self.min_poses < CAMERA_MIN_POSES:
            raise CalibrationInputError(f"CameraCalibrationOptions.min_poses: expected >= {CAMERA_MIN_POSES}, "
                                        f"got {self.min_poses}")
        if self.subpix_half_window_px is not None and self.subpix_half_window_px < 1:
            raise CalibrationInputError(f"CameraCalibrationOptions.subpix_half_window_px: expected >= 1, "
                                        f"got {self.subpix_half_window_px}")


@dataclass(frozen=True, eq=False)
class BoardPose:
    """One pose: rotation (3, 3) and translation_mm (3,) map board to camera frame (X_cam = R X_board + t);
    corners_px (N, 2) the detected corners; rms_px their reprojection error."""

    name: str
    rotation: np.ndarray
    translation_mm: np.ndarray
    corners_px: np.ndarray
    rms_px: float

    @property
    def normal(self) -> np.ndarray:
        """(3,) the board plane's unit normal (board z axis), camera frame."""
        return self.rotation[:, 2]

    @property
    def distance_mm(self) -> float:
        """Signed distance of the board plane from the camera centre along ``normal``, mm."""
        return float(self.normal @ self.translation_mm)


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """K (3, 3) px, distortion (5,) k1 k2 p1 p2 k3, image_size_px (width, height), rms_px (over all
    corners), poses (the used poses), skipped (names of poses whose board was not found)."""

    K: np.ndarray
    distortion: np.ndarray
    image_size_px: tuple[int, int]
    rms_px: float
    poses: tuple[BoardPose, ...]
    skipped: tuple[str, ...] = ()

    def pose(self, name: str) -> BoardPose | None:
        return next((p for p in self.poses if p.name == name), None)


@dataclass(frozen=True)
class ProjectorCalibrationOptions:
    """min_poses : fewest poses a fibre must be seen on to get a ray (2: a line needs two points; more
    give a residual that checks it). max_point_residual_mm : points farther than this from their
    fitted ray are dropped (a wrong fibre is ~3 mm away; board points of a correct one are ~0.01-0.05
    mm off, but a spot cut by an ink frame is 0.3-1 mm off), the farthest point of each fibre per
    round; None keeps all. 0.3 mm: on slsim's rendered 16-pose set the limit 1 mm left a 0.30 mm ray
    fit RMS and 0.057 deg median direction error, 0.3 mm gives 0.15 mm and 0.039 deg (truth: 0.020).
    max_rounds : fit / reject rounds (so up to max_rounds - 1 outliers per fibre). min_span_mm : a
    fibre's board points must spread at least this far along its ray (poses all at one distance
    leave the direction undetermined: 0.05 mm of point noise over 10 mm is 0.3 deg)."""

    min_poses: int = 2
    max_point_residual_mm: float | None = 0.3
    max_rounds: int = 4
    min_span_mm: float = 10.0

    def __post_init__(self):
        if self.min_poses < 2:
            raise CalibrationInputError(f"ProjectorCalibrationOptions.min_poses: a ray needs >= 2 poses, "
                                        f"got {self.min_poses}")
        if self.max_point_residual_mm is not None and not self.max_point_residual_mm > 0:
            raise CalibrationInputError(f"ProjectorCalibrationOptions.max_point_residual_mm: expected > 0, "
                                        f"got {self.max_point_residual_mm}")
        if self.max_rounds < 1:
            raise CalibrationInputError(f"ProjectorCalibrationOptions.max_rounds: expected >= 1, got {self.max_rounds}")
        if not self.min_span_mm >= 0:
            raise CalibrationInputError(f"ProjectorCalibrationOptions.min_span_mm: expected >= 0, "
                                        f"got {self.min_span_mm}")


@dataclass(frozen=True, eq=False)
class PoseSpots:
    """The identified SL spots of one pose: uv_px (M, 2) centroids (distorted pixels), fibre_id (M,)
    (-1: unidentified, ignored)."""

    name: str
    uv_px: np.ndarray
    fibre_id: np.ndarray


@dataclass(frozen=True, eq=False)
class ProjectorCalibration:
    """centre_mm (3,); per calibrated fibre (F): fibre_id, ray_direction (F, 3) unit, ray_rms_mm (RMS
    distance of its board points to its ray), ray_n_poses; uncalibrated_fibres : {fibre id: poses seen};
    centre_fit_rms_mm : RMS over all used points; n_rejected_points : outliers dropped; poses : names of
    the poses used; pose_n_spots : {pose name: spots back-projected}."""

    centre_mm: np.ndarray
    fibre_id: np.ndarray
    ray_direction: np.ndarray
    ray_rms_mm: np.ndarray
    ray_n_poses: np.ndarray
    uncalibrated_fibres: dict[int, int]
    centre_fit_rms_mm: float
    n_rejected_points: int
    poses: tuple[str, ...]
    pose_n_spots: dict[str, int] = field(default_factory=dict)


# --- camera ----------------------------------------------------------------------------------------------

def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) -> (H, W) float32 in [0, 255]: channel sum, 0.5-99.5 % percentiles stretched."""
    g = np.asarray(image, dtype=np.float32)
    if g.ndim == 3:
        g = g.sum(axis=2)
    if g.ndim != 2:
        raise CalibrationInputError(f"image: expected (H, W) or (H, W, C), got shape {np.shape(image)}")
    lo, hi = np.percentile(g, [0.5, 99.5])
    return np.clip((g - lo) * (255.0 / max(float(hi - lo), 1e-30)), 0.0, 255.0).astype(np.float32)


def find_board_corners(image: np.ndarray, board: Checkerboard, *,
                       subpix_half_window_px: int | None = None) -> np.ndarray | None:
    """The board's inner corners in a white-light image: (cols x rows, 2) px (u, v), row by row, or None
    when the board is not found. image : (H, W) or (H, W, C), any linear scale."""
    g = _grey(image)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(g.astype(np.uint8), board.inner_corners, flags=flags)
    if not found:
        return None
    half = subpix_half_window_px
    if half is None:
        cols, rows = board.inner_corners
        c = corners.reshape(rows, cols, 2)
        spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=2).min(),
                      np.linalg.norm(np.diff(c, axis=1), axis=2).min())
        half = int(np.clip(0.4 * (1.0 - board.hollow_fraction) * spacing, 2, 10))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    corners = cv2.cornerSubPix(g, corners.astype(np.float32), (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _named(items) -> list[tuple[str, object]]:
    return list(items.items()) if isinstance(items, Mapping) else [(str(n), x) for n, x in items]


def calibrate_camera(images, board: Checkerboard, *, options: CameraCalibrationOptions | None = None
                     ) -> CameraCalibration:
    """Zhang calibration from white-light board images. images : {pose name: (H, W[, C]) image} or
    (name, image) pairs, all of one size. A pose without a board is skipped with a warning."""
    opts = options or CameraCalibrationOptions()
    corners, skipped, size = {}, [], None
    for name, image in _named(images):
        h, w = np.shape(image)[:2]
        if size is None:
            size = (int(w), int(h))
        elif size != (w, h):
            raise CalibrationInputError(f"{name}: image is {w}x{h} px, the first pose's is {size[0]}x{size[1]}")
        c = find_board_corners(image, board, subpix_half_window_px=opts.subpix_half_window_px)
        if c is None:
            cols, rows = board.inner_corners
            warnings.warn(f"{name}: checkerboard ({cols}x{rows} inner corners) not found; pose skipped",
                          CalibrationWarning, stacklevel=2)
            skipped.append(name)
        else:
            corners[name] = c
    if size is None:
        raise CalibrationInputError("camera calibration: no images")
    return calibrate_camera_from_corners(corners, board, size, options=opts, skipped=skipped)


def calibrate_camera_from_corners(corners: Mapping[str, np.ndarray], board: Checkerboard, image_size_px, *,
                                  options: CameraCalibrationOptions | None = None,
                                  skipped: Iterable[str] = ()) -> CameraCalibration:
    """cv2.calibrateCamera on detected corners: {pose name: (cols x rows, 2) px}. image_size_px : (w, h)."""
    opts = options or CameraCalibrationOptions()
    skipped = tuple(skipped)
    names = list(corners)
    if len(names) < opts.min_poses:
        msg = (f"camera calibration: {len(names)} usable pose(s) ({', '.join(names) or 'none'}), need >= "
               f"{opts.min_poses}")
        raise CalibrationInputError(msg + (f"; board not found in: {', '.join(skipped)}" if skipped else ""))
    obj = board.object_points_mm.astype(np.float32)
    for n in names:
        if np.shape(corners[n]) != (len(obj), 2):
            raise CalibrationInputError(f"{n}: expected {len(obj)} corners (N, 2), got shape {np.shape(corners[n])}")
    img_pts = [np.asarray(corners[n], dtype=np.float32).reshape(-1, 1, 2) for n in names]
    flags = (cv2.CALIB_FIX_K3 if opts.fix_k3 else 0) | (cv2.CALIB_ZERO_TANGENT_DIST if opts.zero_tangent else 0)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    size = (int(image_size_px[0]), int(image_size_px[1]))
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj.reshape(-1, 1, 3)] * len(names), img_pts, size, None,
                                                     None, flags=flags, criteria=criteria)
    dist = np.asarray(dist, dtype=np.float64).ravel()[:5]
    poses = []
    for n, rv, tv in zip(names, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3).astype(np.float64), rv, tv, K, dist)
        err = proj.reshape(-1, 2) - np.asarray(corners[n], dtype=np.float64)
        poses.append(BoardPose(name=n, rotation=cv2.Rodrigues(rv)[0], translation_mm=np.asarray(tv, float).ravel(),
                               corners_px=np.asarray(corners[n], dtype=np.float64),
                               rms_px=float(np.sqrt(np.mean(np.sum(err**2, axis=1))))))
    return CameraCalibration(K=np.asarray(K, dtype=np.float64), distortion=dist, image_size_px=size, rms_px=float(rms),
                             poses=tuple(poses), skipped=skipped)


# --- projector -------------------------------------------------------------------------------------------

def back_project_to_plane(uv_px, K, distortion, pose: BoardPose) -> np.ndarray:
    """(M, 2) distorted pixels -> (M, 3) points mm where their camera rays meet the board plane of
    ``pose`` (NaN where a ray is parallel to it or meets it behind the camera)."""
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if not len(uv):
        return np.zeros((0, 3))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), np.asarray(K, float), np.asarray(distortion, float), None, None,
                             None, criteria).reshape(-1, 2)
    r = np.column_stack([xy, np.ones(len(xy))])
    den = r @ pose.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = pose.distance_mm / den
    s = np.where(np.isfinite(s) & (s > 0), s, np.nan)
    return s[:, None] * r


def fit_line_tls(points_mm) -> tuple[np.ndarray, np.ndarray, float]:
    """Total-least-squares 3-D line through (N >= 2, 3) points: (centroid (3,), unit direction (3,) with
    z >= 0, RMS perpendicular distance mm)."""
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        raise CalibrationInputError(f"fit_line_tls: a line needs >= 2 points, got {len(p)}")
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    d = vt[0] if vt[0, 2] >= 0 else -vt[0]
    q = p - m
    perp = q - np.outer(q @ d, d)
    return m, d, float(np.sqrt(np.mean(np.sum(perp**2, axis=1))))


def _nearest_point(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to the lines through points (L, 3) along dirs (L, 3)."""
    P = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    return np.linalg.solve(P.sum(axis=0), np.einsum("lij,lj->i", P, points))


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (L, 3) orthogonal to each row of d and to each other."""
    a = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(d, e1)


def _common_centre_fit(points: np.ndarray, line: np.ndarray, centre0: np.ndarray, dirs0: np.ndarray):
    """Minimise the perpendicular distances of points (P, 3) (point k on line[k]) to rays C + t d_l:
    returns (C (3,), d (L, 3), distances (P,))."""
    L = len(dirs0)
    e1, e2 = _tangent_basis(dirs0)

    def unpack(x):
        d = dirs0 + x[3::2, None] * e1 + x[4::2, None] * e2
        return x[:3], d / np.linalg.norm(d, axis=1, keepdims=True)

    def residual(x):
        c, d = unpack(x)
        q = points - c
        dk = d[line]
        return (q - np.einsum("ij,ij->i", q, dk)[:, None] * dk).ravel()

    sparsity = lil_matrix((3 * len(points), 3 + 2 * L), dtype=np.int8)
    rows = np.arange(3 * len(points))
    k = rows // 3
    for col in range(3):
        sparsity[rows, col] = 1
    sparsity[rows, 3 + 2 * line[k]] = 1
    sparsity[rows, 4 + 2 * line[k]] = 1
    x0 = np.concatenate([centre0, np.zeros(2 * L)])
    sol = least_squares(residual, x0, jac_sparsity=sparsity, method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12)
    c, d = unpack(sol.x)
    dist = np.linalg.norm(residual(sol.x).reshape(-1, 3), axis=1)
    return c, d, dist


def calibrate_projector(camera: CameraCalibration, spots: Iterable[PoseSpots], *, fibre_ids=None,
                        options: ProjectorCalibrationOptions | None = None) -> ProjectorCalibration:
    """The projector's centre and per-fibre rays from the identified spots of the board poses (module
    docstring). fibre_ids : every fibre the probe has (those never seen are reported as uncalibrated
    with 0 poses; default: the fibres in ``spots``). Spots of a pose the camera calibration does not
    have are left out with a warning; a fibre twice in one pose is left out of that pose."""
    opts = options or ProjectorCalibrationOptions()
    pts, fib, pose_of, used, n_spots = [], [], [], [], {}
    for ps in spots:
        pose = camera.pose(ps.name)
        uv = np.asarray(ps.uv_px, dtype=np.float64).reshape(-1, 2)
        fid = np.asarray(ps.fibre_id, dtype=np.int64).reshape(-1)
        if len(uv) != len(fid):
            raise CalibrationInputError(f"{ps.name}: uv_px has {len(uv)} spots but fibre_id {len(fid)}")
        if pose is None:
            warnings.warn(f"{ps.name}: no board pose (board not found or not in the camera calibration); its "
                          f"{len(uv)} spots are not used", CalibrationWarning, stacklevel=2)
            continue
        keep = (fid >= 0) & np.all(np.isfinite(uv), axis=1)
        ids, count = np.unique(fid[keep], return_counts=True)
        if np.any(count > 1):
            dup = ids[count > 1]
            warnings.warn(f"{ps.name}: fibre(s) {', '.join(map(str, dup))} identified more than once; left out of "
                          f"this pose", CalibrationWarning, stacklevel=2)
            keep &= ~np.isin(fid, dup)
        X = back_project_to_plane(uv[keep], camera.K, camera.distortion, pose)
        ok = np.all(np.isfinite(X), axis=1)
        pts.append(X[ok])
        fib.append(fid[keep][ok])
        pose_of.append(np.full(int(ok.sum()), len(used)))
        used.append(ps.name)
        n_spots[ps.name] = int(ok.sum())
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    fibre = np.concatenate(fib) if fib else np.zeros(0, dtype=np.int64)
    pose_idx = np.concatenate(pose_of) if pose_of else np.zeros(0, dtype=np.int64)
    every = np.unique(np.concatenate([fibre, np.asarray([] if fibre_ids is None else fibre_ids, dtype=np.int64)]))
    active = np.ones(len(points), dtype=bool)
    n_rejected = 0
    limit = np.inf if opts.max_point_residual_mm is None else opts.max_point_residual_mm
    for round_ in range(opts.max_rounds):
        n_poses = {int(f): len(np.unique(pose_idx[active & (fibre == f)])) for f in every}
        cand = np.array([f for f in every if n_poses[int(f)] >= opts.min_poses], dtype=np.int64)
        fits = {int(f): fit_line_tls(points[active & (fibre == f)]) for f in cand}
        span = {f: np.ptp((points[active & (fibre == f)] - m) @ d) for f, (m, d, _) in fits.items()}
        good = np.array([f for f in cand if span[int(f)] >= opts.min_span_mm], dtype=np.int64)
        if len(good) < 2:
            raise CalibrationInputError(f"projector calibration: {len(good)} fibre(s) seen on >= {opts.min_poses} "
                                        f"poses spread over >= {opts.min_span_mm:g} mm (poses used: "
                                        f"{', '.join(used) or 'none'}); a common centre needs >= 2")
        use = active & np.isin(fibre, good)
        line = np.searchsorted(good, fibre[use])
        m0 = np.array([fits[int(f)][0] for f in good])
        d0 = np.array([fits[int(f)][1] for f in good])
        c0 = _nearest_point(m0, d0)
        d0 *= np.sign(np.einsum("ij,ij->i", m0 - c0, d0))[:, None]  # rays leave the centre towards the board
        centre, dirs, dist = _common_centre_fit(points[use], line, c0, d0)
        # per fibre, only its farthest point can be an outlier this round: one misidentified point
        # pulls its fibre's line towards it, so its correct points may be off by more than the limit too
        order = np.lexsort((dist, line))  # by fibre, then distance
        worst = order[np.r_[line[order][1:] != line[order][:-1], True]]  # the farthest point of each fibre
        out = np.zeros(len(dist), dtype=bool)
        out[worst] = dist[worst] > limit
        if not out.any() or round_ == opts.max_rounds - 1:
            break
        n_rejected += int(out.sum())
        active[np.flatnonzero(use)[out]] = False
    rms = np.sqrt(np.bincount(line, dist**2, minlength=len(good)) / np.bincount(line, minlength=len(good)))
    good_set = set(good.tolist())
    missing = {int(f): n_poses[int(f)] for f in every if int(f) not in good_set}
    short = sorted(f for f in missing if f in span)
    if missing:
        few = sorted(set(missing) - set(short))
        parts = [f"{len(few)} seen on fewer than {opts.min_poses} poses: "
                 + ", ".join(f"{f} ({missing[f]} poses)" for f in few)] if few else []
        parts += [f"{len(short)} whose board points spread over < {opts.min_span_mm:g} mm along the ray: "
                  + ", ".join(f"{f} ({span[f]:.1f} mm)" for f in short)] if short else []
        warnings.warn(f"projector calibration: {len(missing)} fibre(s) get no ray: " + "; ".join(parts),
                      CalibrationWarning, stacklevel=2)
    return ProjectorCalibration(centre_mm=centre, fibre_id=good, ray_direction=dirs, ray_rms_mm=rms,
                                ray_n_poses=np.array([n_poses[int(f)] for f in good]), uncalibrated_fibres=missing,
                                centre_fit_rms_mm=float(np.sqrt(np.mean(dist**2))), n_rejected_points=n_rejected,
                                poses=tuple(used), pose_n_spots=n_spots)


def calibration_from_results(camera: CameraCalibration, projector: ProjectorCalibration, *,
                             centre_wavelength_nm: Mapping[int, float] | None = None) -> Calibration:
    """A ``Calibration`` (with its quality record) from the camera and projector results.
    centre_wavelength_nm : {fibre id: nm}, carried through when it covers every calibrated fibre."""
    wl = None
    if centre_wavelength_nm is not None:
        known = [f for f in projector.fibre_id if int(f) in centre_wavelength_nm]
        if len(known) == len(projector.fibre_id):
            wl = np.array([float(centre_wavelength_nm[int(f)]) for f in projector.fibre_id])
        else:
            warnings.warn(f"centre wavelength unknown for {len(projector.fibre_id) - len(known)} calibrated fibre(s); "
                          f"centre_wavelength_nm not written", CalibrationWarning, stacklevel=2)
    quality = {
        "camera_rms_px": camera.rms_px,
        "poses": [{"name": p.name, "rms_px": p.rms_px, "n_spots": projector.pose_n_spots.get(p.name, 0)}
                  for p in camera.poses],
        "skipped_poses": list(camera.skipped),
        "centre_fit_rms_mm": projector.centre_fit_rms_mm,
        "ray_fit_rms_mm": projector.ray_rms_mm,
        "ray_n_poses": projector.ray_n_poses,
        "n_rejected_points": projector.n_rejected_points,
        "uncalibrated_fibres": [{"fibre_id": f, "n_poses": n}
                                for f, n in sorted(projector.uncalibrated_fibres.items())],
    }
    return Calibration(K=camera.K, distortion=camera.distortion, projector_centre_mm=projector.centre_mm,
                       ray_direction=projector.ray_direction, centre_wavelength_nm=wl,
                       image_size_px=camera.image_size_px, fibre_id=projector.fibre_id, quality=quality)


def truth_calibration(frame) -> Calibration:
    """The simulator's true calibration of an slsim frame directory (its ``frame.json``), ready for
    ``save_calibration`` (quality: {"source": "slsim truth", "frame": ...})."""
    calib = load_calibration(Path(frame) / "frame.json")
    return Calibration(**{**calib.__dict__, "quality": {"source": "slsim truth", "frame": str(frame)}})


# --- frames on disk --------------------------------------------------------------------------------------

def board_from_meta(meta: dict, *, where: str) -> Checkerboard | None:
    """The board of a frame's ``target`` record ({"type": "checkerboard", "inner_corners", "square_mm",
    optional "hollow_fraction"})."""
    t = meta.get("target")
    if t is None:  # an slsim frame of a checkerboard scene: its shape table describes the board
        scene = (meta.get("record") or {}).get("scene") or {}
        boards = [sh for sh in scene.get("shape", []) if isinstance(sh, dict) and sh.get("type") == "checkerboard"]
        if not boards:
            return None
        cols, rows = boards[0].get("squares", (10, 7))
        t = {"type": "checkerboard", "inner_corners": [cols - 1, rows - 1],
             "square_mm": boards[0].get("square_mm", 5.0), "hollow_fraction": boards[0].get("hollow_fraction", 0.5)}
    if not isinstance(t, dict) or t.get("type", "checkerboard") != "checkerboard":
        raise CalibrationInputError(f"{where}: target: expected a checkerboard record, got {t!r:.80}")
    try:
        cols, rows = t["inner_corners"]
        return Checkerboard(inner_corners=(int(cols), int(rows)), square_mm=float(t["square_mm"]),
                            hollow_fraction=float(t.get("hollow_fraction", 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationInputError(f"{where}: target: expected inner_corners [cols, rows] and square_mm "
                                    f"({exc})") from None


def _white_image(frame_dir: Path) -> tuple[np.ndarray, dict]:
    """(white-light image, frame.json) of one pose (module docstring's two layouts)."""
    sub = frame_dir / "white"
    if sub.is_dir():
        fd = read_frame(sub, with_truth=False)
        return fd.image, fd.meta
    meta_path, npz_path = frame_dir / "frame.json", frame_dir / "arrays.npz"
    fd = read_frame(frame_dir, with_truth=False)  # checks the frame's format
    with np.load(npz_path, allow_pickle=False) as arrays:
        if "white_image_dn" in arrays.files:
            black = ((fd.meta.get("record") or {}).get("sensor") or {}).get("black_level_dn", 0.0)
            return arrays["white_image_dn"].astype(np.float32) - np.float32(black), fd.meta
        if "white_image" in arrays.files:
            return arrays["white_image"].astype(np.float32), fd.meta
    raise FrameFormatError(f"{npz_path}: white_image: missing (a calibration pose needs a white-light image: arrays "
                         f"white_image_dn or white_image (slsim render --white-image), or white/ and sl/ frame "
                         f"directories in {frame_dir}; see {meta_path.name})")


def _sl_frame(frame_dir: Path) -> Path | None:
    if (frame_dir / "white").is_dir():
        return frame_dir / "sl" if (frame_dir / "sl").is_dir() else None
    return frame_dir


def _truth_spots(fd, name: str) -> tuple[PoseSpots, dict[int, float], np.ndarray]:
    sp = (fd.truth or {}).get("spots") or {}
    need = ("fibre_id", "u_px", "v_px", "status")
    if any(k not in sp for k in need):
        raise FrameFormatError(f"{fd.path / 'arrays.npz'}: spot_{'/'.join(need)}: missing (--truth-correspondences "
                             f"needs the frame's truth)")
    fid = np.asarray(sp["fibre_id"], dtype=np.int64)
    vis = np.asarray(sp["status"]) == "visible"
    uv = np.stack([sp["u_px"], sp["v_px"]], axis=1).astype(np.float64)
    wl = dict(zip(fid.tolist(), np.asarray(sp["centre_wavelength_nm"], float).tolist(), strict=True)) \
        if "centre_wavelength_nm" in sp else {}
    return PoseSpots(name=name, uv_px=uv[vis], fibre_id=fid[vis]), wl, fid


def calibrate_frames(targets, *, board: Checkerboard | None = None, truth_correspondences: bool = False,
                     method: str = "ncut", decode_calibration: Calibration | None = None, filters=None,
                     camera_options: CameraCalibrationOptions | None = None,
                     projector_options: ProjectorCalibrationOptions | None = None) -> Calibration:
    """Calibrate from target poses on disk (module docstring): camera, then projector. Returns the
    ``Calibration`` with its quality record (the warnings raised on the way are in it too).

    targets : pose directories. board : default each frame's ``target`` record. method : the
    decoder (slrecon.decode.DECODE_METHODS). decode_calibration : the prior calibration the decoder identifies spots
    with (default each SL frame's own). filters : the decoder's (default the frame record's)."""
    targets = [Path(t) for t in targets]
    if not targets:
        raise CalibrationInputError("calibrate: no target poses")
    names = [str(t) for t in targets]
    if len(set(names)) != len(names):
        raise CalibrationInputError("calibrate: a target pose is given twice")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        images, the_board = {}, board
        for t, name in zip(targets, names, strict=True):
            img, meta = _white_image(t)
            if board is None:
                b = board_from_meta(meta, where=str(t / "frame.json"))
                if b is None:
                    raise CalibrationInputError(f"{t / 'frame.json'}: target: missing (give --board COLSxROWS and "
                                                f"--square-mm)")
                if the_board is not None and b != the_board:
                    raise CalibrationInputError(f"{t / 'frame.json'}: target: {b} differs from the first pose's "
                                                f"{the_board}")
                the_board = b
            images[name] = img
        camera = calibrate_camera(images, the_board, options=camera_options)
        spots, wavelengths, every = [], {}, []
        for t, name in zip(targets, names, strict=True):
            sl = _sl_frame(t)
            pose = camera.pose(name)
            if sl is None or pose is None:
                continue
            fd = read_frame(sl)
            if truth_correspondences:
                ps, wl, ids = _truth_spots(fd, name)
                wavelengths.update(wl)
                every.extend(ids.tolist())
            else:
                cal = decode_calibration
                if cal is None:
                    cal = calibration_from_meta(fd.meta, where=str(sl / "frame.json"))
                # the reference pattern at the board's depth where the camera axis meets it
                z_ref = pose.distance_mm / pose.normal[2] if pose.normal[2] != 0 else DEFAULT_PLANE_Z_MM
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # decoder warnings: not calibration's
                    res = decode_frame(fd, method=method, filters=filters, calibration=cal,
                                       plane_z_mm=float(abs(z_ref)))
                ps = PoseSpots(name=name, uv_px=res.centroids_px, fibre_id=res.identification.fibre_id)
                if cal.centre_wavelength_nm is not None:
                    wavelengths.update(zip(cal.fibre_id.tolist(), cal.centre_wavelength_nm.tolist(), strict=True))
                every.extend(cal.fibre_id.tolist())
            spots.append(ps)
        if not spots:
            raise CalibrationInputError("projector calibration: no pose has both a found board and an SL image")
        projector = calibrate_projector(camera, spots, fibre_ids=every, options=projector_options)
        calib = calibration_from_results(camera, projector, centre_wavelength_nm=wavelengths or None)
    seen = [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    quality = {**calib.quality, "warnings": seen, "spots": "truth" if truth_correspondences else f"decoder ({method})"}
    return Calibration(**{**calib.__dict__, "quality": quality})
