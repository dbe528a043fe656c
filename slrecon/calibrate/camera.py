"""Camera calibration (paper Section 2.1, first half), from white-light images of a checkerboard.

Zhang's method, OpenCV: per pose ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix`` on the
white-light image, then ``cv2.calibrateCamera`` with the 5-coefficient model (k1 k2 p1 p2 k3): K,
distortion, per-pose board rotation/translation, RMS reprojection error overall and per pose. A
pose whose board is not found is skipped with a ``CalibrationWarning`` naming it; fewer than
``CAMERA_MIN_POSES`` usable poses is a ``CalibrationInputError`` naming the poses. (The two
exception classes are the whole calibration's: the projector's and the frames' too.)
"""
from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from slio.errors import InputError

__all__ = ["CAMERA_MIN_POSES", "CalibrationWarning", "CalibrationInputError", "Checkerboard",
           "CameraCalibrationOptions", "BoardPose", "CameraCalibration", "find_board_corners", "calibrate_camera",
           "calibrate_camera_from_corners"]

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
