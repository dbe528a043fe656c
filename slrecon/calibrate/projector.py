"""Projector calibration (paper Section 2.1, second half): the fibres' rays through one centre,
from the identified SL spots on the camera-calibrated board poses; and the ``Calibration`` of
camera and projector together (``calibration_from_results``).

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
"""
from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from slrecon.calibrate.camera import BoardPose, CalibrationInputError, CalibrationWarning, CameraCalibration
from slrecon.geometry import Calibration

__all__ = ["ProjectorCalibrationOptions", "PoseSpots", "ProjectorCalibration", "back_project_to_plane",
           "fit_line_tls", "calibrate_projector", "calibration_from_results"]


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
