"""The decoder's input: frame directories (slio.frame) and bare image files, read with numpy, json
and OpenCV.

A frame directory holds ``frame.json`` (channels, calibration, record) and ``arrays.npz`` (see
slio/frame.py for the format). What a decoder receives is ``image_dn`` when the frame has a
sensor (the demosaiced RGB or the band stack, uint16 DN) and the noise-free ``image`` otherwise.

``read_frame`` returns a ``FrameData``:

* ``image`` (H, W, C) float32, the decoder's input: ``image_dn`` minus the black level
  (``record.sensor.black_level_dn``), or ``image``;
* ``channel_scale`` (C,): factors that put the channels on one radiometric scale before colour
  vectors are taken: 1 / exposure time of each channel's exposure (a filter wheel auto-exposes every
  band separately, so raw DN ratios are not colour ratios), ones without ``exposure_s``;
* ``truth``: the per-fibre truth columns (``spot_*``), the label image and the noise-free image,
  when present (slsim frames always have them; a real image does not).

``read_frame`` reads through ``slio.frame.FrameDirectory`` what a decoder needs, the image and,
when there, the truth (not ``load_frame``, which needs a whole simulated frame: frames assembled
from real captures have no depth or normals).

``read_image`` reads a bare image file a user brings (no frame.json: the filter set says what its
channels are, the calibration comes separately) as a ``FrameData`` without record or truth:

* ``.npy``: one (H, W, C) or (H, W) array; ``.npz``: an archive of exactly one such array;
* ``.png``, ``.tif``, ``.tiff``: read by OpenCV as stored (``IMREAD_UNCHANGED``: 16-bit or
  float); one page of 1, 3 or 4 channels, or a multi-page TIFF of single-channel pages, one per
  channel (OpenCV reads at most 4 samples per pixel: save a larger band stack that way or as .npy).

The pixels must be linear sensor values (proportional to the light), 16-bit (or more) integers or
floating point: an 8-bit image of any kind is refused (``ImageReadError``), as an 8-bit file is
almost always a display image, gamma-encoded (sRGB: value ~ light^(1/2.2)), whose colour ratios
and intensities are not the light's, and it is quantised to 256 levels where a sensor gives 4096
or more. 8-bit values known to be linear can be saved as float (``image.astype(np.float32)``).

Channels are in the filter set's band order, with one exception: a 3/4-channel PNG/TIFF stores
R, G, B(, A), which OpenCV returns as B, G, R(, A); for a filter set whose channels are named
red/green/blue (``rgb``: blue, green, red) they are taken by name, for any other the file's own
sample order (R, G, B, A) is the band order.
"""
from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slio.calibration import CalibrationError
from slio.errors import InputError
from slio.filters import FilterSet
from slio.frame import FrameDirectory, FrameFormatError
from slrecon.geometry import Calibration

__all__ = ["FrameData", "FrameFormatError", "ImageReadError", "read_frame", "read_image", "IMAGE_SUFFIXES",
           "calibration_from_meta"]

#: file name suffixes ``read_image`` reads (lower case)
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".npz")
_CV2_COLOUR_ORDER = ("blue", "green", "red")  # OpenCV's order of a colour file's samples


class ImageReadError(InputError):
    """An image file the decoder cannot read; the message names the file and what was expected."""


@dataclass(frozen=True, eq=False)
class FrameData:
    """The decoder's view of a frame: ``image`` (H, W, C) float32 (black level removed),
    ``channel_scale`` (C,), ``channels``, ``source`` ("image_dn", "image" or "file"), ``meta``
    (frame.json; {} for a bare image) and ``truth`` ({"spots": {col: (F,)}, "label": (H, W),
    "image": (H, W, C) or None}, or None)."""

    path: Path
    image: np.ndarray
    channel_scale: np.ndarray
    channels: tuple[str, ...]
    source: str
    meta: dict
    truth: dict | None

    @property
    def record(self) -> dict:
        return self.meta.get("record", {}) or {}

    @property
    def calibration_dict(self) -> dict | None:
        return self.meta.get("calibration")

    @property
    def image_name(self) -> str:
        """Where ``image`` comes from, for messages: ``FRAME/arrays.npz: image_dn`` or the image file."""
        return str(self.path) if self.source == "file" else f"{self.path / 'arrays.npz'}: {self.source}"

    def image_sha256(self) -> str:
        """The sha256 (hex) of the decoder's input, ``image`` (dtype, shape, bytes) and ``channel_scale``:
        what identifies the image a decode decoded (decode.json's ``image_sha256``; ~30 ms for a
        1024 x 768 x 8 image)."""
        digest = hashlib.sha256(f"{self.image.dtype.str}{self.image.shape}".encode())
        digest.update(np.ascontiguousarray(self.image).data)
        digest.update(np.asarray(self.channel_scale, dtype=np.float64).tobytes())
        return digest.hexdigest()

    def truth_correspondences(self) -> tuple[np.ndarray, np.ndarray]:
        """The spots a manual decoding finds (``--truth-correspondences``, slbench's ``manual``): every
        fibre whose beam axis the camera sees ("visible") and that carries light (a broken fibre, power
        0, makes no spot): (uv_px (N, 2) float64, fibre_id (N,) int64). FrameFormatError naming the
        arrays when the frame has no truth."""
        sp = (self.truth or {}).get("spots") or {}
        need = ("fibre_id", "u_px", "v_px", "status")
        if any(k not in sp for k in need):
            raise FrameFormatError(f"{self.path / 'arrays.npz'}: spot_{'/'.join(need)}: missing "
                                   f"(--truth-correspondences needs the frame's truth)")
        seen = np.asarray(sp["status"]) == "visible"
        if "power_w" in sp:  # frames written before it have no broken fibres to leave out
            seen &= np.asarray(sp["power_w"], dtype=np.float64) > 0
        uv = np.stack([sp["u_px"], sp["v_px"]], axis=1).astype(np.float64)
        return uv[seen], np.asarray(sp["fibre_id"], dtype=np.int64)[seen]

    def check_calibration(self, calibration: Calibration) -> None:
        """CalibrationError unless ``calibration`` fits this image's size (CalibrationData.check_image_size)."""
        height, width = self.image.shape[:2]
        calibration.check_image_size(width, height, image=self.image_name)


def calibration_from_meta(meta: dict, *, where: str = "frame.json") -> Calibration:
    """The frame's calibration (``frame.json``'s ``calibration``); CalibrationError when it is missing."""
    calib = meta.get("calibration")
    if calib is None:
        raise CalibrationError(f"{where}: calibration: missing (pass --calib FILE.json)")
    return Calibration.from_dict(calib, where=f"{where}: calibration")


def read_frame(path, *, prefer: str = "image_dn", with_truth: bool = True) -> FrameData:
    """Open a frame directory. prefer : "image_dn" (the camera's output, if present) or "image"."""
    with FrameDirectory(path) as fd:
        meta, channels, npz_path = fd.meta, fd.channels, fd.npz_path
        key = "image_dn" if prefer == "image_dn" and fd.has("image_dn") else "image"
        raw = fd.array(key)
        if raw.ndim == 2:
            raw = raw[..., None]
        if raw.ndim != 3:
            raise FrameFormatError(f"{npz_path}: {key}: expected shape (H, W, C), got {raw.shape}")
        if raw.shape[2] != len(channels):
            raise FrameFormatError(f"{npz_path}: {key}: has {raw.shape[2]} channels but {fd.meta_path.name} "
                                   f"channels lists {len(channels)}")
        image = raw.astype(np.float32)
        scale = np.ones(len(channels))
        if key == "image_dn":
            sensor = fd.record.get("sensor") or {}
            image -= np.float32(sensor.get("black_level_dn", 0.0))
            if fd.has("exposure_s"):
                exp = np.asarray(fd.array("exposure_s"), dtype=np.float64).ravel()
                if exp.size == len(channels):
                    scale = 1.0 / exp
                elif exp.size != 1:
                    raise FrameFormatError(f"{npz_path}: exposure_s: expected 1 or {len(channels)} exposures, "
                                           f"got {exp.size}")
                if not np.all(np.isfinite(scale) & (scale > 0)):
                    raise FrameFormatError(f"{npz_path}: exposure_s: expected positive exposure times")
        truth = None
        columns = fd.spot_columns()
        if with_truth and fd.has("label") and columns:
            truth = {"spots": {c: fd.array(f"spot_{c}") for c in columns}, "label": fd.array("label"),
                     "image": fd.array("image") if fd.has("image") else None}
    return FrameData(path=fd.path, image=image, channel_scale=scale, channels=channels, source=key, meta=meta,
                     truth=truth)


def _load_array(path: Path) -> np.ndarray:
    """The one array of a .npy file or .npz archive."""
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.ndarray):
            return data
        with data:
            if len(data.files) == 1:
                return data[data.files[0]]
            names = data.files
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ImageReadError(f"{path}: not a readable {path.suffix} file ({exc})") from None
    raise ImageReadError(f"{path}: expected an archive of one image array, got {len(names)} ({', '.join(names[:8])})")


def _load_cv2(path: Path) -> tuple[np.ndarray, bool]:
    """(pages stacked (H, W, C) or one page, True if that page is a 3/4-channel OpenCV colour image)."""
    logging = cv2.utils.logging
    level = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)  # OpenCV's own log lines would break the one-line error
    try:
        ok, pages = cv2.imreadmulti(str(path), flags=cv2.IMREAD_UNCHANGED)
    finally:
        logging.setLogLevel(level)
    if not ok or not pages:
        raise ImageReadError(f"{path}: cannot read it as an image (OpenCV reads PNG and TIFF of 1, 3 or 4 samples "
                             f"per pixel; save a band stack as a multi-page TIFF, one page per channel, or .npy)")
    if len(pages) == 1:
        return pages[0], pages[0].ndim == 3 and pages[0].shape[2] in (3, 4)
    if any(p.ndim != 2 or p.shape != pages[0].shape or p.dtype != pages[0].dtype for p in pages):
        raise ImageReadError(f"{path}: a multi-page image must have one single-channel page per channel, all of "
                             f"one size and type; got {len(pages)} pages of shapes {sorted({p.shape for p in pages})}")
    return np.stack(pages, axis=2), False


def read_image(path, filters: FilterSet, *, black_level_dn: float = 0.0) -> FrameData:
    """A bare image file (module docstring) as the decoder's input: image (H, W, C) float32 in
    ``filters``' band order, minus ``black_level_dn`` (the sensor's offset, in the file's units);
    channel_scale ones (one exposure); no calibration, record or truth."""
    path = Path(path)
    if not np.isfinite(black_level_dn):
        raise ImageReadError(f"{path}: black level: expected a finite number of DN, got {black_level_dn}")
    if not path.is_file():
        raise ImageReadError(f"{path}: not found (expected an image file: {', '.join(IMAGE_SUFFIXES)})")
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ImageReadError(f"{path}: unknown image type {path.suffix!r} (expected {', '.join(IMAGE_SUFFIXES)})")
    if suffix in (".npy", ".npz"):
        raw, colour = _load_array(path), False
    else:
        raw, colour = _load_cv2(path)
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):  # bool is neither
        raise ImageReadError(f"{path}: dtype {raw.dtype}: expected integer or floating-point pixels")
    if np.issubdtype(raw.dtype, np.integer) and raw.dtype.itemsize == 1:
        raise ImageReadError(f"{path}: dtype {raw.dtype}: expected 16-bit integer or floating-point linear values "
                             f"(an 8-bit image is a gamma-encoded display image, not the sensor's linear values; save "
                             f"the raw read-out as 16-bit PNG/TIFF, or linear 8-bit values as float .npy)")
    if raw.ndim == 2:
        raw = raw[..., None]
    if raw.ndim != 3 or min(raw.shape) < 1:
        raise ImageReadError(f"{path}: expected an image of shape (H, W, C) or (H, W), got {raw.shape}")
    names = filters.names
    if raw.shape[2] != len(names):
        raise ImageReadError(f"{path}: has {raw.shape[2]} channels but the filter set {filters.source} has "
                             f"{len(names)} ({', '.join(names)})")
    if colour:
        named = sorted(names) == sorted(_CV2_COLOUR_ORDER)
        raw = raw[..., [_CV2_COLOUR_ORDER.index(n) for n in names] if named else [2, 1, 0, 3][:len(names)]]
    image = raw.astype(np.float32) - np.float32(black_level_dn)
    return FrameData(path=path, image=image, channel_scale=np.ones(len(names)), channels=tuple(names), source="file",
                     meta={}, truth=None)
