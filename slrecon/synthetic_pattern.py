"""Synthetic SL geometry without the renderer: a probe-like calibration and exact spot positions.

For tests and quick experiments of identification: ``probe_calibration`` builds a calibration dict
shaped like an slsim frame's (camera K and distortion, projector centre, 127 ray directions on a
hexagonal lattice with a random fibre order, each fibre's wavelength), and ``spots_on_plane`` /
``spots_on_sphere`` give where the rays hit a surface and where those points appear in the image.
Colours come from any ``FilterSet`` (``FilterSet.response``). Conventions as
slrecon.geometry (camera frame, x right, y down, z forward, mm).
"""
from __future__ import annotations

import numpy as np

from slrecon.geometry import Calibration

__all__ = ["probe_calibration", "spots_on_plane", "spots_on_sphere"]


def _rotation(toe_in_deg: float, roll_deg: float) -> np.ndarray:
    a, r = np.radians(toe_in_deg), np.radians(roll_deg)
    yaw = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    roll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return yaw @ roll


def probe_calibration(*, n_rings: int = 6, pitch_rad: float = 0.0327, centre_mm=(50.0, 0.0, 0.0),
                      toe_in_deg: float = 12.5, roll_deg: float = 0.0, image_size_px=(1024, 768),
                      hfov_deg: float = 60.0, distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
                      wavelength_range_nm=(420.0, 750.0), seed: int = 0) -> dict:
    """A calibration dict like slsim's (K, distortion, projector_centre_mm, ray_direction (F, 3),
    centre_wavelength_nm (F,), image_size_px). Fibre i has wavelength linspace(range)[i]; its
    place on the hexagon (n_rings rings, F = 1 + 3 n (n + 1)) is a seeded random permutation."""
    qr = [(q, r) for q in range(-n_rings, n_rings + 1) for r in range(-n_rings, n_rings + 1)
          if max(abs(q), abs(r), abs(q + r)) <= n_rings]
    q, r = np.array(qr, dtype=np.float64).T
    xy = np.stack([q + 0.5 * r, np.sqrt(3) / 2 * r], axis=1) * pitch_rad
    order = np.random.default_rng(seed).permutation(len(xy))
    xy = xy[order]
    b = np.column_stack([xy, np.ones(len(xy))])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    d = b @ _rotation(toe_in_deg, roll_deg).T
    w, h = image_size_px
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    K = [[f, 0.0, 0.5 * w - 0.5], [0.0, f, 0.5 * h - 0.5], [0.0, 0.0, 1.0]]
    return {"image_size_px": [int(w), int(h)], "K": K, "distortion": [float(x) for x in distortion],
            "projector_centre_mm": [float(x) for x in centre_mm], "ray_direction": d.tolist(),
            "centre_wavelength_nm": np.linspace(*wavelength_range_nm, len(d)).tolist()}


def _finish(calib: Calibration, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    uv = np.full((calib.n_fibres, 2), np.nan)
    ok = np.all(np.isfinite(points), axis=1)
    uv[ok] = calib.project(points[ok])
    inside = np.all(np.isfinite(uv), axis=1)
    if calib.image_size_px is not None:
        w, h = calib.image_size_px
        inside &= (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    return uv, points, inside


def spots_on_plane(calibration, point_mm, normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays hitting the plane through ``point_mm`` with ``normal``: ((F, 2) image positions px,
    (F, 3) hit points mm, (F,) bool hit in front and inside the image). NaN where missed."""
    calib = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
    p0, n = np.asarray(point_mm, dtype=np.float64), np.asarray(normal, dtype=np.float64)
    c, d = calib.projector_centre_mm, calib.ray_direction
    den = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((p0 - c) @ n) / den
    t = np.where((t > 0) & np.isfinite(t), t, np.nan)
    return _finish(calib, c + t[:, None] * d)


def spots_on_sphere(calibration, centre_mm, radius_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays hitting a sphere (first intersection); returns as ``spots_on_plane`` (occlusion of the
    camera's view by the sphere itself is tested too: points on its far side are not 'inside')."""
    calib = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
    s0 = np.asarray(centre_mm, dtype=np.float64)
    c, d = calib.projector_centre_mm, calib.ray_direction
    oc = c - s0
    b = d @ oc
    disc = b**2 - (oc @ oc - radius_mm**2)
    t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.nan)
    t = np.where(t > 0, t, np.nan)
    pts = c + t[:, None] * d
    uv, pts, inside = _finish(calib, pts)
    # camera visibility: the point's normal must face the camera (origin)
    nrm = (pts - s0) / radius_mm
    facing = np.einsum("ij,ij->i", nrm, -pts) > 0
    return uv, pts, inside & np.nan_to_num(facing, nan=False).astype(bool)
