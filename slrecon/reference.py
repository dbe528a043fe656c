"""The reference pattern: where each fibre's spot appears on a reference plane, and its colour.

The paper identifies spots by comparison with "a reference image on which all the spots are
manually identified beforehand" (Section 2.4). Here the reference is built from the calibration:

* position: fibre f's ray C + t d_f meets the plane z = ``plane_z_mm`` (camera frame, default the
  100 mm working distance) at one point, projected with K and the OpenCV distortion
  (cv2.projectPoints) to (u_f, v_f);
* colour: the unit colour vector the camera records for the fibre's narrow band, i.e. the filter
  transmissions at its centre wavelength, (T_1(lambda_f), ..., T_C(lambda_f)) / |.|
  (``from_calibration``); or, as in the paper, measured on a labelled reference image: the unit
  vector of the summed channel values over each fibre's labelled pixels (``from_labelled_image``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slio.filters import FilterSet
from slrecon.geometry import Calibration
from slrecon.preprocess import colour_vectors

__all__ = ["ReferencePattern", "DEFAULT_PLANE_Z_MM"]

DEFAULT_PLANE_Z_MM = 100.0


def _plane_positions(calib: Calibration, plane_z_mm: float) -> np.ndarray:
    pts = calib.ray_points_at_depth([plane_z_mm])[:, 0, :]  # (F, 3), NaN if the ray never reaches it
    uv = np.full((calib.n_fibres, 2), np.nan)
    ok = np.all(np.isfinite(pts), axis=1)
    uv[ok] = calib.project(pts[ok])
    return uv


@dataclass(frozen=True, eq=False)
class ReferencePattern:
    """Per fibre f (F = calibration.n_fibres, index = ray index):

    uv_px : (F, 2) expected image position on the reference plane (NaN: the ray misses it).
    colour : (F, C) unit colour vector (zero rows: unknown colour, e.g. a fibre absent from a
        labelled reference image and no filters given).
    wavelength_nm : (F,) centre wavelength (NaN when unknown).
    fibre_id : (F,) fibre ids (the calibration's).
    plane_z_mm : the reference plane's depth. calibration : the Calibration. source : "filters"
        or "labelled image".
    """

    uv_px: np.ndarray
    colour: np.ndarray
    wavelength_nm: np.ndarray
    fibre_id: np.ndarray
    plane_z_mm: float
    calibration: Calibration
    source: str = "filters"

    @property
    def n_fibres(self) -> int:
        return len(self.uv_px)

    @property
    def n_channels(self) -> int:
        return self.colour.shape[1]

    @property
    def valid(self) -> np.ndarray:
        """(F,) bool: a finite reference position and a known colour."""
        return np.all(np.isfinite(self.uv_px), axis=1) & np.any(self.colour != 0, axis=1)

    @classmethod
    def from_calibration(cls, calibration: Calibration | dict, filters: FilterSet, *,
                         plane_z_mm: float = DEFAULT_PLANE_Z_MM, wavelength_nm=None) -> ReferencePattern:
        """Positions from the calibration, colours from the filter curves at each fibre's centre
        wavelength (``wavelength_nm`` (F,), default the calibration's ``centre_wavelength_nm``)."""
        calib = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
        wl = calib.centre_wavelength_nm if wavelength_nm is None else np.asarray(wavelength_nm, dtype=np.float64)
        if wl is None:
            raise ValueError("ReferencePattern.from_calibration: no centre wavelengths (calibration has no "
                             "centre_wavelength_nm; pass wavelength_nm)")
        if wl.shape != (calib.n_fibres,):
            raise ValueError(f"ReferencePattern.from_calibration: wavelength_nm: expected ({calib.n_fibres},), "
                             f"got {wl.shape}")
        colour = colour_vectors(filters.response(wl))
        return cls(uv_px=_plane_positions(calib, plane_z_mm), colour=colour, wavelength_nm=wl.copy(),
                   fibre_id=calib.fibre_id.copy(), plane_z_mm=float(plane_z_mm), calibration=calib,
                   source="filters")

    @classmethod
    def from_labelled_image(cls, calibration: Calibration | dict, image: np.ndarray, label: np.ndarray, *,
                            channel_scale=None, plane_z_mm: float = DEFAULT_PLANE_Z_MM, min_pixels: int = 3,
                            filters: FilterSet | None = None) -> ReferencePattern:
        """The paper's labelled reference image: colour vectors measured on it.

        image : (H, W, C) linear image of the pattern (e.g. a plane frame's ``image`` or its
        ``image_dn`` minus black level); label : (H, W) int, the fibre (ray index) lighting each
        pixel, -1 none; channel_scale : (C,) per-channel factors applied before the colour is taken
        (1 / exposure for a filter wheel). A fibre with fewer than ``min_pixels`` labelled pixels
        takes its colour from ``filters`` when given, else has no colour (a zero row, never matched).
        Positions are the reference plane's (``from_calibration``), so the pattern's geometry is the
        calibrated one wherever the reference image was taken.
        """
        calib = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
        image = np.asarray(image, dtype=np.float64)
        label = np.asarray(label)
        if image.ndim != 3 or label.shape != image.shape[:2]:
            raise ValueError(f"ReferencePattern.from_labelled_image: expected image (H, W, C) and label (H, W), "
                             f"got {image.shape} and {label.shape}")
        scale = np.ones(image.shape[2]) if channel_scale is None else np.asarray(channel_scale, dtype=np.float64)
        F = calib.n_fibres
        lab = label.ravel()
        keep = (lab >= 0) & (lab < F)
        flat = image.reshape(-1, image.shape[2])[keep] * scale[None, :]
        sums = np.zeros((F, image.shape[2]))
        np.add.at(sums, lab[keep], flat)
        count = np.bincount(lab[keep], minlength=F)
        colour = colour_vectors(sums)
        few = count < min_pixels
        colour[few] = 0.0
        wl = (calib.centre_wavelength_nm.copy() if calib.centre_wavelength_nm is not None else np.full(F, np.nan))
        if filters is not None and few.any() and calib.centre_wavelength_nm is not None:
            colour[few] = colour_vectors(filters.response(calib.centre_wavelength_nm[few]))
        return cls(uv_px=_plane_positions(calib, plane_z_mm), colour=colour, wavelength_nm=wl,
                   fibre_id=calib.fibre_id.copy(), plane_z_mm=float(plane_z_mm), calibration=calib,
                   source="labelled image")
