"""The calibration of a camera-projector system: its one definition, for frames and calibration files.

Conventions: camera frame = world frame, x right, y down, z forward, mm; pixel (row j, column i)
has its centre at (u, v) = (i, j); lens distortion is OpenCV's (k1, k2, p1, p2, k3). The projector
is a single centre of projection (``projector_centre_mm``) from which fibre f's beam leaves along
the unit vector ``ray_direction[f]`` (camera frame).

The fields (``CalibrationData.to_dict``; a frame's ``frame.json`` holds them as ``calibration``)::

    image_size_px         [width, height] or absent
    K                     [3][3] intrinsic matrix, px
    distortion            [5] OpenCV k1 k2 p1 p2 k3 (4, 5, 8, 12 or 14 coefficients)
    camera_pose           (a simulated frame) "identity: the camera frame is the world frame"
    projector_centre_mm   [3] camera frame
    projector_rotation    (optional) [3][3] camera-from-projector rotation (the simulator's truth)
    fibre_id              (optional, default 0..F-1) [F] distinct ids of the fibres that have a ray
    ray_direction         [F][3] unit vectors, camera frame; row i belongs to fibre_id[i]
    centre_wavelength_nm  (optional) [F] each fibre's centre wavelength

A calibration file (``save_calibration`` / ``CalibrationData.load``) is one JSON object, format
"slrecon-calibration", version 1: a header (``format``, ``version``, ``created_by``), the fields
above and an informative ``quality`` record (e.g. camera_rms_px, poses [{name, rms_px, n_spots}],
ray_fit_rms_mm [F] and ray_n_poses [F] aligned with fibre_id, centre_fit_rms_mm,
uncalibrated_fibres [{fibre_id, n_poses}], warnings). ``CalibrationData.load`` also reads a frame's
``frame.json`` (its ``calibration``) and a bare object without the header. A missing key, a wrong
shape, duplicate fibre ids or a missing (null) or non-finite ray is a ``CalibrationError`` that
names the file, the key and the fibre.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slio.atomic import write_file_atomic
from slio.errors import InputError, OutputExistsError
from slio.jsonable import json_ready
from slio.validate import read_json

__all__ = ["CalibrationData", "CalibrationError", "CALIBRATION_FORMAT", "CALIBRATION_VERSION", "CAMERA_POSE",
           "simulated_calibration", "save_calibration"]

CALIBRATION_FORMAT = "slrecon-calibration"
CALIBRATION_VERSION = 1
#: the camera's pose in a simulated frame: the camera frame is the world frame
CAMERA_POSE = "identity: the camera frame is the world frame"


class CalibrationError(InputError):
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
class CalibrationData:
    """Camera intrinsics and the probe's rays (module docstring).

    K : (3, 3) intrinsic matrix, px. distortion : (D,) OpenCV coefficients. projector_centre_mm : (3,).
    ray_direction : (F, 3) unit vectors, camera frame. fibre_id : (F,) ids of the rays (default 0..F-1).
    centre_wavelength_nm : (F,) or None. image_size_px : (width, height) or None.
    projector_rotation : (3, 3) or None. quality : the calibration file's informative record or None.
    """

    K: np.ndarray
    distortion: np.ndarray
    projector_centre_mm: np.ndarray
    ray_direction: np.ndarray
    centre_wavelength_nm: np.ndarray | None = None
    image_size_px: tuple[int, int] | None = None
    fibre_id: np.ndarray = field(default=None)
    quality: dict | None = None
    projector_rotation: np.ndarray | None = None

    def __post_init__(self):
        if self.fibre_id is None:
            object.__setattr__(self, "fibre_id", np.arange(len(self.ray_direction)))

    @property
    def n_fibres(self) -> int:
        return len(self.ray_direction)

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "calibration") -> CalibrationData:
        """From a calibration file's object or a frame's ``calibration`` (other keys are ignored). A dict
        with a ``format`` key must be format "slrecon-calibration", version 1. Rays are normalised."""
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if "format" in d:
            if d["format"] != CALIBRATION_FORMAT:
                raise CalibrationError(f"{where}: format: expected {CALIBRATION_FORMAT!r}, got {d['format']!r}")
            if "version" not in d:
                raise CalibrationError(f"{where}: version: missing")
            if d["version"] != CALIBRATION_VERSION:
                raise CalibrationError(f"{where}: version: this software reads {CALIBRATION_FORMAT} version "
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
        rotation = _array(d, "projector_rotation", (3, 3), where) if d.get("projector_rotation") is not None else None
        quality = d.get("quality")
        if quality is not None and not isinstance(quality, dict):
            raise CalibrationError(f"{where}: quality: expected a JSON object, got {type(quality).__name__}")
        return cls(K=K, distortion=dist, projector_centre_mm=centre, ray_direction=rays / norm[:, None],
                   centre_wavelength_nm=wl, image_size_px=size, fibre_id=ids, quality=quality,
                   projector_rotation=rotation)

    def to_dict(self) -> dict:
        """The fields (module docstring), without header or quality: what ``from_dict`` reads back."""
        out = {"K": self.K.tolist(), "distortion": self.distortion.tolist(),
               "projector_centre_mm": self.projector_centre_mm.tolist(), "ray_direction": self.ray_direction.tolist(),
               "fibre_id": self.fibre_id.tolist()}
        if self.centre_wavelength_nm is not None:
            out["centre_wavelength_nm"] = self.centre_wavelength_nm.tolist()
        if self.image_size_px is not None:
            out["image_size_px"] = list(self.image_size_px)
        if self.projector_rotation is not None:
            out["projector_rotation"] = self.projector_rotation.tolist()
        return out

    @classmethod
    def load(cls, path) -> CalibrationData:
        """A calibration file, a frame's ``frame.json`` (its ``calibration``) or a bare calibration object."""
        path = Path(path)
        data = read_json(path, error=CalibrationError)
        if isinstance(data, dict) and "calibration" in data and "K" not in data:
            return cls.from_dict(data["calibration"], where=f"{path}: calibration")
        return cls.from_dict(data, where=str(path))

    def to_file_dict(self, *, created_by: str = "slrecon") -> dict:
        """The calibration file's object (module docstring): header, fields and quality."""
        out = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "created_by": created_by,
               "image_size_px": list(self.image_size_px) if self.image_size_px is not None else None}
        out.update(self.to_dict())
        if self.quality is not None:
            out["quality"] = json_ready(self.quality)
        return out


def simulated_calibration(*, image_size_px: tuple[int, int], K, distortion, projector_centre_mm, projector_rotation,
                          ray_direction, centre_wavelength_nm) -> dict:
    """The ``calibration`` a simulated frame records (the true one): every fibre, in id order, with the
    camera pose and the projector's rotation."""
    return {"image_size_px": [int(image_size_px[0]), int(image_size_px[1])], "K": np.asarray(K).tolist(),
            "distortion": list(distortion), "camera_pose": CAMERA_POSE,
            "projector_centre_mm": np.asarray(projector_centre_mm).tolist(),
            "projector_rotation": np.asarray(projector_rotation).tolist(),
            "ray_direction": np.asarray(ray_direction).tolist(),
            "centre_wavelength_nm": np.asarray(centre_wavelength_nm).tolist()}


def save_calibration(calibration: CalibrationData, path, *, created_by: str = "slrecon",
                     overwrite: bool = False) -> Path:
    """Write ``calibration`` as a calibration file (module docstring), atomically. The object is read
    back with ``CalibrationData.from_dict`` before writing, so a file that is written can be loaded
    (a NaN ray raises CalibrationError naming the fibre). Returns the path."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: already exists (use --force to replace it)")
    d = calibration.to_file_dict(created_by=created_by)
    CalibrationData.from_dict(d, where=str(path))
    return write_file_atomic(path, json.dumps(d, indent=1) + "\n")
