"""Reading slsim frame directories with numpy and json only (no slsim import), and atomic output.

A frame directory holds ``frame.json`` (channels, calibration, record) and ``arrays.npz`` (see
slsim/frame.py for the format). What a decoder receives is ``image_dn`` when the frame has a
sensor (the demosaiced RGB or the band stack, uint16 DN) and the noise-free ``image`` otherwise.

``read_frame`` returns a ``FrameData``:

* ``image`` (H, W, C) float32, the decoder's input: ``image_dn`` minus the black level
  (``record.sensor.black_level_dn``), or ``image``;
* ``channel_scale`` (C,): factors that put the channels on one radiometric scale before colour
  vectors are taken: 1 / exposure time of each channel's exposure (a filter wheel auto-exposes every
  band separately, so raw DN ratios are not colour ratios), ones without ``exposure_s``;
* ``truth``: the per-fibre truth columns (``spot_*``), the label image and the noise-free image,
  when present (slsim frames always have them; a real image does not).
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slrecon.geometry import Calibration, CalibrationError
from slsim.frame import write_dir_atomic  # the one atomic directory writer (no Mitsuba)

__all__ = ["FrameData", "FrameReadError", "read_frame", "calibration_from_meta", "write_dir_atomic",
           "write_file_atomic"]

FRAME_FORMAT = "slsim-frame"


class FrameReadError(ValueError):
    """Not a readable frame directory; the message names the file and field."""


@dataclass(frozen=True, eq=False)
class FrameData:
    path: Path
    image: np.ndarray
    channel_scale: np.ndarray
    channels: tuple[str, ...]
    source: str                       # "image_dn" or "image"
    meta: dict                        # frame.json
    truth: dict | None                # {"spots": {col: (F,)}, "label": (H, W), "image": (H, W, C)} or None

    @property
    def record(self) -> dict:
        return self.meta.get("record", {}) or {}

    @property
    def calibration_dict(self) -> dict | None:
        return self.meta.get("calibration")


def calibration_from_meta(meta: dict, *, where: str = "frame.json") -> Calibration:
    """The frame's calibration (``frame.json``'s ``calibration``); CalibrationError when it is missing."""
    calib = meta.get("calibration")
    if calib is None:
        raise CalibrationError(f"{where}: calibration: missing (pass --calib FILE.json)")
    return Calibration.from_dict(calib, where=f"{where}: calibration")


def read_frame(path, *, prefer: str = "image_dn", with_truth: bool = True) -> FrameData:
    """Open an slsim frame directory. prefer : "image_dn" (the camera's output, if present) or "image"."""
    path = Path(path)
    meta_path, npz_path = path / "frame.json", path / "arrays.npz"
    if not path.is_dir():
        raise FrameReadError(f"{path}: not a directory (expected a frame directory with frame.json and arrays.npz)")
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise FrameReadError(f"{meta_path}: not found (is {path} a frame directory?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise FrameReadError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FRAME_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise FrameReadError(f"{meta_path}: format: expected {FRAME_FORMAT!r}, got {got!r}")
    channels = meta.get("channels")
    if not isinstance(channels, list) or not channels:
        raise FrameReadError(f"{meta_path}: channels: expected a non-empty list of channel names")
    if not npz_path.is_file():
        raise FrameReadError(f"{npz_path}: not found")
    try:
        arrays = np.load(npz_path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise FrameReadError(f"{npz_path}: not a readable npz archive ({exc})") from None
    with arrays:
        files = set(arrays.files)
        key = "image_dn" if prefer == "image_dn" and "image_dn" in files else "image"
        if key not in files:
            raise FrameReadError(f"{npz_path}: image: missing")
        raw = arrays[key]
        if raw.ndim == 2:
            raw = raw[..., None]
        if raw.ndim != 3:
            raise FrameReadError(f"{npz_path}: {key}: expected shape (H, W, C), got {raw.shape}")
        if raw.shape[2] != len(channels):
            raise FrameReadError(f"{npz_path}: {key}: has {raw.shape[2]} channels but {meta_path.name} channels "
                                 f"lists {len(channels)}")
        image = raw.astype(np.float32)
        scale = np.ones(len(channels))
        if key == "image_dn":
            sensor = (meta.get("record") or {}).get("sensor") or {}
            image -= np.float32(sensor.get("black_level_dn", 0.0))
            if "exposure_s" in files:
                exp = np.asarray(arrays["exposure_s"], dtype=np.float64).ravel()
                if exp.size == len(channels):
                    scale = 1.0 / exp
                elif exp.size != 1:
                    raise FrameReadError(f"{npz_path}: exposure_s: expected 1 or {len(channels)} exposures, "
                                         f"got {exp.size}")
                if not np.all(np.isfinite(scale) & (scale > 0)):
                    raise FrameReadError(f"{npz_path}: exposure_s: expected positive exposure times")
        truth = None
        if with_truth and "label" in files and any(f.startswith("spot_") for f in files):
            cols = meta.get("spot_columns") or [f[5:] for f in files if f.startswith("spot_")]
            truth = {"spots": {c: arrays[f"spot_{c}"] for c in cols if f"spot_{c}" in files},
                     "label": arrays["label"], "image": arrays["image"] if "image" in files else None}
    return FrameData(path=path, image=image, channel_scale=scale, channels=tuple(channels), source=key, meta=meta,
                     truth=truth)


def write_file_atomic(path, text: str) -> Path:
    """Write a text file atomically (temporary file in the same directory, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
