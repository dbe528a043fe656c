"""Camera-projector geometry of a calibrated SL system: projection, fibre rays, epipolar distances.

Conventions (as slsim): camera frame = world frame, x right, y down, z forward, mm; pixel (row j,
column i) has its centre at (u, v) = (i, j); lens distortion is OpenCV's (k1, k2, p1, p2, k3),
applied with ``cv2.projectPoints``. The projector is a single centre of projection
(``projector_centre_mm``) from which fibre f's beam leaves along the unit vector
``ray_direction[f]`` (camera frame): its 3-D points are C + t d, t > 0.

Fibre f's epipolar curve is the image of its ray: a straight line for a pinhole camera, a slightly
bent curve with distortion. It is sampled here as a polyline of the projections of points on the
ray at depths z (camera z) spaced uniformly in 1/z between ``z_range_mm`` (image position is
close to linear in 1/z), and the epipolar distance of a spot is its distance to that polyline.

Calibration file (``save_calibration`` / ``load_calibration``): one JSON object, format
"slrecon-calibration", version 1; the keys of an slsim frame's ``calibration`` plus a header and
a quality record::

    format                "slrecon-calibration"
    version               1 (a file of another version is refused)
    created_by            free text: "slrecon calibrate", "slsim truth (FRAME)", ...
    image_size_px         [width, height] or null
    K                     [3][3] intrinsic matrix, px
    distortion            [5] OpenCV k1 k2 p1 p2 k3
    projector_centre_mm   [3] camera frame
    fibre_id              [F] distinct ids of the fibres that have a ray (uncalibrated fibres are left out)
    ray_direction         [F][3] unit vectors, camera frame; row i belongs to fibre_id[i]
    centre_wavelength_nm  [F] (optional) each fibre's centre wavelength
    quality               (optional, informative) e.g. camera_rms_px, poses [{name, rms_px, n_spots}],
                          ray_fit_rms_mm [F] and ray_n_poses [F] (aligned with fibre_id),
                          centre_fit_rms_mm, uncalibrated_fibres [{fibre_id, n_poses}], warnings

``load_calibration`` also reads an slsim ``frame.json`` (its ``calibration``) and a bare
calibration object without the header (what ``slrecon decode --calib`` accepted before).
A missing key, a wrong shape, duplicate fibre ids or a missing (null) or non-finite ray is a
``CalibrationError`` that names the file, the key and the fibre.
"""
from __future__ import annotations

import json
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from slrecon._kernels import polyline_distance
from slsim.config import read_json

__all__ = ["Calibration", "CalibrationError", "DEFAULT_Z_RANGE_MM", "CALIBRATION_FORMAT", "CALIBRATION_VERSION",
           "load_calibration", "save_calibration"]

CALIBRATION_FORMAT = "slrecon-calibration"
CALIBRATION_VERSION = 1

#: Depth range (camera z, mm) over which fibre rays are projected for the epipolar test: an
#: endoscope's working range around the 100 mm working distance, wide enough for the sphere
#: scene's backdrop at 170 mm.
DEFAULT_Z_RANGE_MM = (20.0, 400.0)
EPIPOLAR_WINDOW = 3  # segments searched on each side of a spot's projection on a fibre's epipolar chord


#: each calibration's epipolar polylines, per (depth range, samples, fibres): read-only arrays
_POLYLINES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class CalibrationError(ValueError):
    """A calibration dict/file that cannot be used; the message names the field."""


def _array(d: dict, key: str, shape: tuple, where: str) -> np.ndarray:
    if key not in d:
        raise CalibrationError(f"{where}: {key}: missing")
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: {key}: expected numbers of shape {shape}, got {d[key]!r:.60}") from exc
    if len(shape) != a.ndim or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        raise CalibrationError(f"{where}: {key}: expected shape {tuple('N' if s is None else s for s in shape)}, "
                               f"got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{where}: {key}: contains non-finite values")
    return a


def _fibre_list(ids: np.ndarray, limit: int = 10) -> str:
    shown = ", ".join(str(int(i)) for i in ids[:limit])
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > limit else "")


def _ray_row(r):
    if r is None:
        return [np.nan] * 3
    if isinstance(r, (list, tuple)):
        return [np.nan if x is None else x for x in r]
    return r


def _rays(d: dict, where: str) -> np.ndarray:
    """ray_direction as (F, 3) float64; a null row becomes NaN (reported later by fibre id)."""
    if "ray_direction" not in d:
        raise CalibrationError(f"{where}: ray_direction: missing")
    raw = d["ray_direction"]
    if isinstance(raw, (list, tuple)):
        raw = [_ray_row(r) for r in raw]
    try:
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: ray_direction: expected numbers of shape (F, 3), "
                               f"got {d['ray_direction']!r:.60}") from exc
    if a.ndim != 2 or a.shape[1] != 3:
        raise CalibrationError(f"{where}: ray_direction: expected shape (F, 3), got {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class Calibration:
    """Camera intrinsics and the probe's rays (the fields of an slsim frame's ``calibration``).

    K : (3, 3) intrinsic matrix, px. distortion : (5,) OpenCV k1 k2 p1 p2 k3. projector_centre_mm : (3,).
    ray_direction : (F, 3) unit vectors, camera frame. centre_wavelength_nm : (F,) or None.
    image_size_px : (width, height) or None. fibre_id : (F,) ids of the rays (default 0..F-1).
    quality : the calibration file's informative ``quality`` record (module docstring) or None.
    """

    K: np.ndarray
    distortion: np.ndarray
    projector_centre_mm: np.ndarray
    ray_direction: np.ndarray
    centre_wavelength_nm: np.ndarray | None = None
    image_size_px: tuple[int, int] | None = None
    fibre_id: np.ndarray = field(default=None)
    quality: dict | None = None

    def __post_init__(self):
        if self.fibre_id is None:
            object.__setattr__(self, "fibre_id", np.arange(len(self.ray_direction)))

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "calibration") -> Calibration:
        """From a calibration file's object or a dict like ``frame.json``'s ``calibration`` (other keys are
        ignored). A dict with a ``format`` key must be format "slrecon-calibration", version 1."""
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if "format" in d:
            if d["format"] != CALIBRATION_FORMAT:
                raise CalibrationError(f"{where}: format: expected {CALIBRATION_FORMAT!r}, got {d['format']!r}")
            if "version" not in d:
                raise CalibrationError(f"{where}: version: missing")
            if d["version"] != CALIBRATION_VERSION:
                raise CalibrationError(f"{where}: version: this slrecon reads {CALIBRATION_FORMAT} version "
                                       f"{CALIBRATION_VERSION}, the file is version {d['version']!r}")
        K = _array(d, "K", (3, 3), where)
        dist = _array(d, "distortion", (None,), where) if "distortion" in d else np.zeros(5)
        if dist.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{where}: distortion: expected 4, 5, 8, 12 or 14 OpenCV coefficients, "
                                   f"got {dist.size}")
        centre = _array(d, "projector_centre_mm", (3,), where)
        rays = _rays(d, where)
        ids = np.arange(len(rays))
        if "fibre_id" in d:
            fid = _array(d, "fibre_id", (len(rays),), where)
            if np.any(fid != np.round(fid)):
                raise CalibrationError(f"{where}: fibre_id: expected integers")
            ids = fid.astype(np.int64)
            uniq, count = np.unique(ids, return_counts=True)
            if np.any(count > 1):
                raise CalibrationError(f"{where}: fibre_id: fibre {_fibre_list(uniq[count > 1])} listed more than once")
        norm = np.linalg.norm(rays, axis=1)
        bad = ~(np.isfinite(norm) & (norm > 0))
        if bad.any():
            raise CalibrationError(f"{where}: ray_direction: fibre {_fibre_list(ids[bad])}: missing, non-finite or "
                                   f"zero-length ray (leave an uncalibrated fibre out of fibre_id, or recalibrate)")
        wl = _array(d, "centre_wavelength_nm", (len(rays),), where) if d.get("centre_wavelength_nm") is not None \
            else None
        size = None
        if d.get("image_size_px") is not None:
            s = _array(d, "image_size_px", (2,), where)
            size = (int(s[0]), int(s[1]))
        quality = d.get("quality")
        if quality is not None and not isinstance(quality, dict):
            raise CalibrationError(f"{where}: quality: expected a JSON object, got {type(quality).__name__}")
        return cls(K=K, distortion=dist, projector_centre_mm=centre, ray_direction=rays / norm[:, None],
                   centre_wavelength_nm=wl, image_size_px=size, fibre_id=ids, quality=quality)

    def to_dict(self) -> dict:
        """The calibration's fields as in an slsim frame's ``calibration`` (no header, no quality)."""
        out = {"K": self.K.tolist(), "distortion": self.distortion.tolist(),
               "projector_centre_mm": self.projector_centre_mm.tolist(), "ray_direction": self.ray_direction.tolist(),
               "fibre_id": self.fibre_id.tolist()}
        if self.centre_wavelength_nm is not None:
            out["centre_wavelength_nm"] = self.centre_wavelength_nm.tolist()
        if self.image_size_px is not None:
            out["image_size_px"] = list(self.image_size_px)
        return out

    def to_file_dict(self, *, created_by: str = "slrecon") -> dict:
        """The calibration file's object (module docstring): header, fields and quality."""
        out = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "created_by": created_by,
               "image_size_px": list(self.image_size_px) if self.image_size_px is not None else None}
        out.update(self.to_dict())
        if self.quality is not None:
            out["quality"] = _json_ready(self.quality)
        return out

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

    @property
    def n_fibres(self) -> int:
        return len(self.ray_direction)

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


def _json_ready(x):
    """numpy values -> JSON values (non-finite floats -> null)."""
    if isinstance(x, dict):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_json_ready(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def save_calibration(calibration: Calibration, path, *, created_by: str = "slrecon", overwrite: bool = False) -> Path:
    """Write ``calibration`` as a calibration file (module docstring), atomically. The object is read
    back with ``Calibration.from_dict`` before writing, so a file that is written can be loaded
    (a NaN ray raises CalibrationError naming the fibre). Returns the path."""
    from slrecon.io import write_file_atomic  # slrecon.io imports this module

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (use --force to replace it)")
    d = calibration.to_file_dict(created_by=created_by)
    Calibration.from_dict(d, where=str(path))
    return write_file_atomic(path, json.dumps(d, indent=1) + "\n")


def load_calibration(path) -> Calibration:
    """A calibration file (format "slrecon-calibration", version 1), an slsim ``frame.json`` (its
    ``calibration``) or a bare calibration object. Raises CalibrationError naming the file and field."""
    path = Path(path)
    data = read_json(path, error=CalibrationError)
    if isinstance(data, dict) and "calibration" in data and "K" not in data:
        return Calibration.from_dict(data["calibration"], where=f"{path}: calibration")
    return Calibration.from_dict(data, where=str(path))
