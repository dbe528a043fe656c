"""Camera-projector geometry of a calibrated SL system: projection, fibre rays, epipolar distances,
triangulation. ``Calibration`` is the calibration's data (slio.calibration.CalibrationData: its
fields, file format and validation) with these operations.

Conventions (as slio.calibration): camera frame = world frame, x right, y down, z forward, mm;
pixel (row j, column i) has its centre at (u, v) = (i, j); lens distortion is OpenCV's (k1, k2,
p1, p2, k3), applied with ``cv2.projectPoints``. The projector is a single centre of projection
(``projector_centre_mm``) from which fibre f's beam leaves along the unit vector
``ray_direction[f]`` (camera frame): its 3-D points are C + t d, t > 0.

Fibre f's epipolar curve is the image of its ray: a straight line for a pinhole camera, a slightly
bent curve with distortion. It is sampled here as a polyline of the projections of points on the
ray at depths z (camera z) spaced uniformly in 1/z between ``z_range_mm`` (image position is
close to linear in 1/z), and the epipolar distance of a spot is its distance to that polyline.
"""
from __future__ import annotations

import weakref

import cv2
import numpy as np

from slio.calibration import CalibrationData, CalibrationError, is_calibration_file, save_calibration
from slrecon._geometry_kernels import polyline_distance

__all__ = ["Calibration", "CalibrationError", "DEFAULT_Z_RANGE_MM", "load_calibration", "save_calibration",
           "is_calibration_file"]

#: Depth range (camera z, mm) over which fibre rays are projected for the epipolar test: an
#: endoscope's working range around the 100 mm working distance, wide enough for the sphere
#: scene's backdrop at 170 mm.
DEFAULT_Z_RANGE_MM = (20.0, 400.0)
EPIPOLAR_WINDOW = 3  # segments searched on each side of a spot's projection on a fibre's epipolar chord


#: each calibration's epipolar polylines, per (depth range, samples, fibres): read-only arrays
_POLYLINES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class Calibration(CalibrationData):
    """A calibration (slio.calibration.CalibrationData: K, distortion, projector_centre_mm,
    ray_direction (F, 3), fibre_id (F,), centre_wavelength_nm, image_size_px, quality) with the
    geometry of projection, epipolar curves and triangulation. ``Calibration.from_dict`` and
    ``Calibration.load`` read and validate it (CalibrationError naming the file and field)."""

    def ray_index(self, fibre_id) -> np.ndarray:
        """Row of each fibre id in ``ray_direction``: (N,) int64, -1 for an id without a ray."""
        fid = np.asarray(fibre_id, dtype=np.int64).reshape(-1)
        out = np.full(len(fid), -1, dtype=np.int64)
        if self.n_fibres:
            order = np.argsort(self.fibre_id)
            ids = self.fibre_id[order]
            pos = np.minimum(np.searchsorted(ids, fid), len(ids) - 1)
            hit = ids[pos] == fid
            out[hit] = order[pos[hit]]
        return out

    # --- projection ---------------------------------------------------------------------------------

    def project(self, points_mm) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) (u, v) px with K and distortion (cv2.projectPoints).
        Points with z <= 0 give NaN."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        out = np.full((len(p), 2), np.nan)
        front = p[:, 2] > 1e-9
        if front.any():
            uv, _ = cv2.projectPoints(p[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.distortion)
            out[front] = uv.reshape(-1, 2)
        return out

    def pixel_rays(self, uv) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) unit camera-ray directions (cv2.undistortPoints, iterated to 1e-12)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.distortion, None, None, None,
                                 criteria).reshape(-1, 2)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def ray_points_at_depth(self, z_mm, fibres=None) -> np.ndarray:
        """Points of the fibre rays at camera depth(s) z: (F, Z, 3) (NaN where a ray never reaches z)."""
        fibres = np.arange(self.n_fibres) if fibres is None else np.asarray(fibres)
        z = np.atleast_1d(np.asarray(z_mm, dtype=np.float64))
        d = self.ray_direction[fibres]
        c = self.projector_centre_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z[None, :] - c[2]) / d[:, 2:3]  # (F, Z)
        t = np.where(t > 0, t, np.nan)
        return c[None, None, :] + t[:, :, None] * d[:, None, :]

    def epipolar_polylines(self, *, z_range_mm=DEFAULT_Z_RANGE_MM, n_samples: int = 48,
                           fibres=None) -> tuple[np.ndarray, np.ndarray]:
        """Each fibre's epipolar curve: (polylines (F, S, 2) px, depths (S,) mm), S = n_samples, depths
        uniform in 1/z over ``z_range_mm`` (nearest first). Vertices behind the camera are NaN.
        Computed once per calibration and arguments (cached; the arrays are read-only)."""
        z0, z1 = map(float, z_range_mm)
        if not 0 < z0 < z1:
            raise ValueError(f"epipolar_polylines: z_range_mm must be 0 < near < far, got {z_range_mm}")
        if n_samples < 2:
            raise ValueError(f"epipolar_polylines: n_samples must be >= 2, got {n_samples}")
        key = (z0, z1, int(n_samples), None if fibres is None else tuple(np.asarray(fibres).ravel().tolist()))
        cache = _POLYLINES.setdefault(self, {})
        if key not in cache:  # a calibration is not modified after it is built: one projection per stream
            z = 1.0 / np.linspace(1.0 / z0, 1.0 / z1, n_samples)
            pts = self.ray_points_at_depth(z, fibres)
            uv = self.project(pts.reshape(-1, 3)).reshape(pts.shape[0], pts.shape[1], 2)
            uv.flags.writeable = False
            z.flags.writeable = False
            cache[key] = (uv, z)
        return cache[key]

    def epipolar_distance(self, uv, *, fibres=None, z_range_mm=DEFAULT_Z_RANGE_MM, n_samples: int = 48,
                          return_depth: bool = False):
        """Distance (px) of each spot to each fibre's epipolar polyline: (N, F) float64.

        uv : (N, 2) spot centroids. fibres : indices into the rays (default all). With
        ``return_depth`` also (N, F) the depth (mm, camera z) at the closest point of the polyline
        (interpolated in 1/z along the closest segment): the spot's depth if it is that fibre's.

        An epipolar curve is a slightly bent line whose vertices advance monotonically along its
        chord. The closest point q of the curve to a spot at distance d projects onto the chord
        within d of the spot's own projection, so searching EPIPOLAR_WINDOW segments on each side of
        that projection is exact whenever d <= EPIPOLAR_WINDOW x the shortest segment's extent
        along the chord (tens of px: identification only tests distances of a few px); beyond, the
        value is an upper bound (>= the distance to the whole curve). If any fibre's curve is not
        monotone along its chord or has vertices behind the camera, every curve is searched whole.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        lines, z = self.epipolar_polylines(z_range_mm=z_range_mm, n_samples=n_samples, fibres=fibres)
        chord = lines[:, -1] - lines[:, 0]
        length = np.linalg.norm(chord, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            e = chord / length[:, None]
        along = np.einsum("fsk,fk->fs", lines - lines[:, :1], e)  # (F, S) vertex positions along the chord
        windowed = np.isfinite(along).all(axis=1) & (length > 0) & np.all(np.diff(along, axis=1) > 0, axis=1)
        window = EPIPOLAR_WINDOW if windowed.all() else -1  # rare: search every curve whole
        dist, seg, t = polyline_distance(uv, np.ascontiguousarray(lines, dtype=np.float64),
                                         np.ascontiguousarray(np.where(windowed[:, None], along, 0.0)),
                                         np.ascontiguousarray(np.where(windowed[:, None], e, 0.0)), window)
        if not return_depth:
            return dist
        inv = (1.0 / z[seg]) * (1 - t) + (1.0 / z[seg + 1]) * t
        return dist, 1.0 / inv

    def triangulate(self, uv, fibres, *, return_ranges: bool = False):
        """Midpoint triangulation of spots with their fibres: ((N, 3) points mm, (N,) gap mm between
        the camera ray and the fibre ray at their closest approach). NaN for a fibre index < 0.

        uv : (N, 2) px (distorted: undistorted here). fibres : (N,) row indices into the rays
        (``ray_index`` maps fibre ids). With ``return_ranges`` also ((N,) camera range, (N,)
        projector range) mm along the two rays at the closest approach (negative: behind)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        fibres = np.asarray(fibres, dtype=np.int64).reshape(-1)
        out, gap = np.full((len(uv), 3), np.nan), np.full(len(uv), np.nan)
        s_cam, t_proj = np.full(len(uv), np.nan), np.full(len(uv), np.nan)
        ok = fibres >= 0
        if ok.any():
            r = self.pixel_rays(uv[ok])
            d = self.ray_direction[fibres[ok]]
            c = self.projector_centre_mm
            # minimise |s r - (c + t d)|: [r.r, -r.d; r.d, -d.d] [s, t] = [r.c, d.c]
            rd = np.einsum("ij,ij->i", r, d)
            rc, dc = r @ c, d @ c
            den = 1.0 - rd**2
            den = np.where(np.abs(den) > 1e-12, den, np.nan)
            s = (rc - rd * dc) / den
            t = (rd * rc - dc) / den
            p1, p2 = s[:, None] * r, c + t[:, None] * d
            out[ok] = 0.5 * (p1 + p2)
            gap[ok] = np.linalg.norm(p1 - p2, axis=1)
            s_cam[ok], t_proj[ok] = s, t
        if return_ranges:
            return out, gap, s_cam, t_proj
        return out, gap


def load_calibration(path) -> Calibration:
    """A calibration file (format "slrecon-calibration", version 1), an slsim ``frame.json`` (its
    ``calibration``) or a bare calibration object. Raises CalibrationError naming the file and field."""
    return Calibration.load(path)
