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
names the file, the key and the fibre; so is a value no real system has (plausibility bounds, so
that a mistyped calibration is an error, not a decode that silently identifies nothing): K not of
OpenCV's form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (OpenCV ignores a skew and the
last row: such a K would be used as another one), a distortion coefficient beyond
``DISTORTION_BOUNDS``, a centre wavelength outside ``WAVELENGTH_RANGE_NM``, a projector centre
farther than ``MAX_PROJECTOR_DISTANCE_MM``, fibre ids that are not integers >= 0, and, against the
image size (``image_size_px``, or the image's where a calibration meets one:
``CalibrationData.check_image_size``), a principal point far outside the image or a focal length
giving a field of view outside 0.6-178 deg.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slio.atomic import write_file_atomic
from slio.errors import InputError, OutputExistsError
from slio.jsonable import json_ready
from slio.validate import read_json

__all__ = ["CalibrationData", "CalibrationError", "CALIBRATION_FORMAT", "CALIBRATION_VERSION", "CAMERA_POSE",
           "DISTORTION_BOUNDS", "WAVELENGTH_RANGE_NM", "MAX_PROJECTOR_DISTANCE_MM", "FOCAL_RANGE_IMAGE_SIZES",
           "simulated_calibration", "save_calibration", "is_calibration_file"]

CALIBRATION_FORMAT = "slrecon-calibration"
CALIBRATION_VERSION = 1
#: the camera's pose in a simulated frame: the camera frame is the world frame
CAMERA_POSE = "identity: the camera frame is the world frame"

#: The largest magnitude of each OpenCV distortion coefficient, in OpenCV's order (k1 k2 p1 p2 k3 k4 k5 k6
#: s1 s2 s3 s4 tau_x tau_y). A real lens is nearly a pinhole near its axis: at the normalised radius
#: r = 0.1 (5.7 deg off axis) its distortion moves an image point by at most a few percent of r (the
#: strongly barrel-distorted wide-angle lenses of endoscopes, k1 ~ -0.5: 0.5 %). Each bound is where
#: the coefficient's term alone would move it there by ~100 % of r, far beyond any lens: radial k1..k6
#: (r^2, r^4, r^6 terms, k4..k6 in the rational model's denominator) 1 / r^2n = 1e2, 1e4, 1e6;
#: tangential p1, p2 (displacement <= 3 |p| r^2) 3; thin prism s1, s3 (r^2) 1 / r = 10 and s2, s4 (r^4)
#: 1 / r^3 = 1e3; the sensor tilts tau_x, tau_y (rad) pi / 4, a 45 deg tilt no camera has. A
#: coefficient beyond its bound is a mistake (units, a transcription, a diverged fit; e.g. k1 = 1e10),
#: with which every spot's ray would miss the image.
DISTORTION_BOUNDS = {"k1": 1e2, "k2": 1e4, "p1": 3.0, "p2": 3.0, "k3": 1e6, "k4": 1e2, "k5": 1e4, "k6": 1e6,
                     "s1": 10.0, "s2": 1e3, "s3": 10.0, "s4": 1e3, "tau_x": math.pi / 4, "tau_y": math.pi / 4}
#: the centre wavelengths a fibre can have, nm: what camera sensors see (silicon 200-1100 nm, InGaAs to
#: 2600 nm), with a margin
WAVELENGTH_RANGE_NM = (100.0, 3000.0)
#: the projector centre's largest distance from the camera, mm (10 m, the bound slsim puts on a scene)
MAX_PROJECTOR_DISTANCE_MM = 10_000.0
#: the focal length's range in image sizes (fx / width, fy / height): fields of view 0.6-178 deg
FOCAL_RANGE_IMAGE_SIZES = (0.01, 100.0)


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


def _check_camera_matrix(K: np.ndarray, where: str) -> None:
    """K of OpenCV's form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0 (cv2.projectPoints reads fx,
    fy, cx, cy alone: a skew or another last row would silently be a different camera)."""
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise CalibrationError(f"{where}: K: expected positive focal lengths K[0][0] (fx) and K[1][1] (fy), "
                               f"got fx = {fx:g}, fy = {fy:g}")
    with np.errstate(over="ignore"):  # (a skew over a tiny fx is as wrong as any other)
        zeros = np.array([K[0, 1] / fx, K[1, 0] / fy, K[2, 0], K[2, 1], K[2, 2] - 1.0])
    if np.any(np.abs(zeros) > 1e-9):
        raise CalibrationError(f"{where}: K: expected the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (OpenCV's camera "
                               f"matrix, no skew), got {K.tolist()}")


def _check_intrinsics_for(K: np.ndarray, width_px: int, height_px: int, where: str) -> None:
    """A principal point within half an image of the image (a lens's axis meets the sensor near its
    centre; a crop moves it off centre, never far outside) and a focal length of 0.01-100 image sizes."""
    cx, cy = K[0, 2], K[1, 2]
    if not (-width_px / 2 <= cx <= 1.5 * width_px and -height_px / 2 <= cy <= 1.5 * height_px):
        raise CalibrationError(f"{where}: K: principal point ({cx:g}, {cy:g}) px is far outside the {width_px} x "
                               f"{height_px} image (expected within half an image of it)")
    low, high = FOCAL_RANGE_IMAGE_SIZES
    for name, f, size in (("fx", K[0, 0], width_px), ("fy", K[1, 1], height_px)):
        if not low * size <= f <= high * size:
            fov = 2 * math.degrees(math.atan2(size, 2 * float(f)))
            raise CalibrationError(f"{where}: K: focal length {name} = {f:g} px gives a field of view of {fov:.3g} deg "
                                   f"over the image's {size} px (expected {name} of {low:g}-{high:g} x {size} px: "
                                   f"0.6-178 deg)")


def _check_distortion(dist: np.ndarray, where: str) -> None:
    """Each coefficient within its DISTORTION_BOUNDS (in OpenCV's order: dist has 4-14 of them)."""
    for i, (name, value) in enumerate(zip(DISTORTION_BOUNDS, dist)):
        bound = DISTORTION_BOUNDS[name]
        if abs(value) > bound:
            raise CalibrationError(f"{where}: distortion[{i}] ({name}): expected |{name}| <= {bound:g} (no real lens "
                                   f"comes near; slio.calibration.DISTORTION_BOUNDS), got {value:g}")


def _fibre_list(ids: np.ndarray, limit: int = 10) -> str:
    shown = ", ".join(str(int(i)) for i in ids[:limit])
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > limit else "")


def _number_list(values: np.ndarray, limit: int = 5) -> str:
    shown = ", ".join(f"{v:g}" for v in values[:limit])
    return shown + (", ..." if len(values) > limit else "")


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
    source : where it was read from (a file, or a frame's ``frame.json: calibration``), for messages;
    None when built in memory.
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
    source: str | None = None

    def __post_init__(self):
        if self.fibre_id is None:
            object.__setattr__(self, "fibre_id", np.arange(len(self.ray_direction)))

    @property
    def n_fibres(self) -> int:
        return len(self.ray_direction)

    def check_image_size(self, width_px: int, height_px: int, *, image: str) -> None:
        """CalibrationError unless this calibration fits the image ``image`` (its name, for the message)
        of width_px x height_px: the ``image_size_px`` it records, if any, is that size, and its principal
        point and focal length are plausible for it (module docstring)."""
        where = self.source or "calibration"
        if self.image_size_px is not None and tuple(self.image_size_px) != (width_px, height_px):
            raise CalibrationError(f"{where}: image_size_px: {tuple(self.image_size_px)} but the image is {width_px} x "
                                   f"{height_px} ({image}): a calibration of another camera or resolution")
        _check_intrinsics_for(self.K, width_px, height_px, where)

    def difference(self, other: CalibrationData, *, rtol: float = 1e-9) -> str | None:
        """The first field in which ``other`` is another calibration than this one, or None: image size and
        fibre ids exactly, the numbers (rays matched by fibre id) within ``rtol`` (relative; 1e-12
        absolute for zeros), so that the same calibration read from a frame's frame.json and from a
        calibration file written from it (whose rays are normalised once more: 1e-16 apart) is the same."""
        def close(a, b) -> bool:
            if a is None or b is None:
                return a is None and b is None
            return np.shape(a) == np.shape(b) and np.allclose(a, b, rtol=rtol, atol=1e-12)

        if self.image_size_px != other.image_size_px:
            return "image_size_px"
        if sorted(self.fibre_id.tolist()) != sorted(other.fibre_id.tolist()):
            return "fibre_id"
        mine, theirs = np.argsort(self.fibre_id), np.argsort(other.fibre_id)
        wavelengths = [None if c.centre_wavelength_nm is None else c.centre_wavelength_nm[order]
                       for c, order in ((self, mine), (other, theirs))]
        for name, a, b in (("K", self.K, other.K), ("distortion", self.distortion, other.distortion),
                           ("projector_centre_mm", self.projector_centre_mm, other.projector_centre_mm),
                           ("ray_direction", self.ray_direction[mine], other.ray_direction[theirs]),
                           ("centre_wavelength_nm", *wavelengths)):
            if not close(a, b):
                return name
        return None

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
        _check_camera_matrix(K, where)
        dist = _array(d, "distortion", (None,), where) if "distortion" in d else np.zeros(5)
        if dist.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{where}: distortion: expected 4, 5, 8, 12 or 14 OpenCV coefficients, "
                                   f"got {dist.size}")
        _check_distortion(dist, where)
        centre = _array(d, "projector_centre_mm", (3,), where)
        # (the largest coordinate first: the norm of huge ones would overflow)
        if np.max(np.abs(centre)) > MAX_PROJECTOR_DISTANCE_MM or np.linalg.norm(centre) > MAX_PROJECTOR_DISTANCE_MM:
            raise CalibrationError(f"{where}: projector_centre_mm: {centre.tolist()} is farther than "
                                   f"{MAX_PROJECTOR_DISTANCE_MM:g} mm from the camera (expected mm, camera frame)")
        rays = _rays(d, where)
        ids = np.arange(len(rays))
        if "fibre_id" in d:
            fid = _array(d, "fibre_id", (len(rays),), where)
            if np.any(fid != np.round(fid)) or np.any(fid < 0) or np.any(fid > np.iinfo(np.int32).max):
                raise CalibrationError(f"{where}: fibre_id: expected integers 0-{np.iinfo(np.int32).max} (-1 means "
                                       f"'no fibre' to the decoder)")
            ids = fid.astype(np.int64)
            uniq, count = np.unique(ids, return_counts=True)
            if np.any(count > 1):
                raise CalibrationError(f"{where}: fibre_id: fibre {_fibre_list(uniq[count > 1])} listed more than once")
        with np.errstate(over="ignore", under="ignore"):  # (a length beyond float64's range is refused below)
            norm = np.linalg.norm(rays, axis=1)
        bad = ~(np.isfinite(norm) & (norm > 0))
        if bad.any():
            raise CalibrationError(f"{where}: ray_direction: fibre {_fibre_list(ids[bad])}: missing, non-finite or "
                                   f"zero-length ray (leave an uncalibrated fibre out of fibre_id, or recalibrate)")
        wl = _array(d, "centre_wavelength_nm", (len(rays),), where) if d.get("centre_wavelength_nm") is not None \
            else None
        low, high = WAVELENGTH_RANGE_NM
        if wl is not None and np.any((wl < low) | (wl > high)):
            bad = (wl < low) | (wl > high)
            raise CalibrationError(f"{where}: centre_wavelength_nm: fibre {_fibre_list(ids[bad])}: expected "
                                   f"{low:g}-{high:g} nm, got {_number_list(wl[bad])}")
        size = None
        if d.get("image_size_px") is not None:
            s = _array(d, "image_size_px", (2,), where)
            if np.any(s != np.round(s)) or np.any(s < 1):
                raise CalibrationError(f"{where}: image_size_px: expected [width, height], integers >= 1, "
                                       f"got {s.tolist()}")
            size = (int(s[0]), int(s[1]))
            _check_intrinsics_for(K, *size, where)
        rotation = _array(d, "projector_rotation", (3, 3), where) if d.get("projector_rotation") is not None else None
        quality = d.get("quality")
        if quality is not None and not isinstance(quality, dict):
            raise CalibrationError(f"{where}: quality: expected a JSON object, got {type(quality).__name__}")
        return cls(K=K, distortion=dist, projector_centre_mm=centre, ray_direction=rays / norm[:, None],
                   centre_wavelength_nm=wl, image_size_px=size, fibre_id=ids, quality=quality,
                   projector_rotation=rotation, source=where)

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


def is_calibration_file(path) -> bool:
    """Whether ``path`` is a calibration file this project wrote (a JSON object of format
    "slrecon-calibration"): what ``--force`` may replace."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("format") == CALIBRATION_FORMAT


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
