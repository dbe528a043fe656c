"""The labelled frame on disk: one directory, written atomically, read with numpy and json alone.

Layout of a frame directory (format "slsim-frame", version 1)::

    frame.json   metadata: format/version, channel names and units, array shapes, the true
                 calibration (slio.calibration), and the record (the frame's specification:
                 scene, camera, filter set, probe, render settings, versions) that renders this
                 frame again bit for bit
    arrays.npz   image (H, W, C) float32, noise-free: linear band radiance W/(mm^2 sr) without a
                 sensor, mean photo-electrons per pixel with one (``image_units`` says which);
                 depth_mm (H, W) float32 (NaN: no surface); normal (H, W, 3) float32; label (H, W)
                 int16 (fibre lighting the pixel directly, -1: none); spot_* (127,) per-fibre truth
                 columns (all at the first exposure). Optional, when present:
                 band_time_s (C,), band_spot_uv_px (C, 127, 2), band_spot_status (C, 127),
                 band_label (C, H, W): truth of each channel's own exposure (sequential capture);
                 raw_dn (H, W) RGGB Bayer plane or (H, W, C) uint16, image_dn (H, W, C) uint16 (what
                 a decoder receives: demosaiced, or the band stack), exposure_s (E,) per exposure;
                 white_image (H, W, C) float32 (same units as image) and white_image_dn (H, W, C)
                 uint16: the scene under the endoscope's white light alone (calibration, texture)
    spots.csv    the per-fibre truth as a table (fibre_id, wavelength, hit point, u/v, status, ...)
    scene.ply    the ground-truth mesh (camera frame, mm)
    preview.png  false-colour picture; labels.png the same with the true spot labels drawn on it

``save_frame`` writes one; ``load_frame`` reads a whole simulated frame; ``FrameDirectory`` reads
what a consumer needs of any frame directory (a decoder: the image and, when there, the truth; a
frame assembled from real captures has no depth or normals).
"""
from __future__ import annotations

import csv
import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from slio.atomic import write_dir_atomic
from slio.errors import InputError
from slio.npz import write_npz
from slio.validate import read_json

__all__ = ["Frame", "FrameDirectory", "FrameFormatError", "save_frame", "load_frame", "is_frame_dir",
           "FRAME_FORMAT",
           "FRAME_VERSION", "RADIANCE_UNITS", "ELECTRON_UNITS", "REQUIRED_ARRAYS", "OPTIONAL_ARRAYS"]

FRAME_FORMAT = "slsim-frame"
FRAME_VERSION = 1
RADIANCE_UNITS = "W mm^-2 sr^-1 (linear radiance integrated against each channel's response)"
ELECTRON_UNITS = "mean photo-electrons per pixel per exposure (noise-free)"
REQUIRED_ARRAYS = ("image", "depth_mm", "normal", "label")
OPTIONAL_ARRAYS = ("band_time_s", "band_spot_uv_px", "band_spot_status", "band_label", "raw_dn", "image_dn",
                   "exposure_s", "white_image", "white_image_dn")


class FrameFormatError(InputError):
    """A directory that is not a readable frame; the message names the file, member or field."""


@dataclass(frozen=True, eq=False)
class Frame:
    """A labelled SL frame. Arrays as in the module docstring; ``spots`` maps column -> (127,) array."""

    image: np.ndarray
    channels: tuple[str, ...]
    depth_mm: np.ndarray
    normal: np.ndarray
    label: np.ndarray
    spots: dict[str, np.ndarray]
    calibration: dict
    record: dict
    image_units: str = RADIANCE_UNITS
    band_time_s: np.ndarray | None = None
    band_spot_uv_px: np.ndarray | None = None
    band_spot_status: np.ndarray | None = None
    band_label: np.ndarray | None = None
    raw_dn: np.ndarray | None = None
    image_dn: np.ndarray | None = None
    exposure_s: np.ndarray | None = None
    white_image: np.ndarray | None = None
    white_image_dn: np.ndarray | None = None

    @property
    def visible(self) -> np.ndarray:
        """(127,) bool: the spot's centre is on a surface the camera sees, inside the image."""
        return self.spots["status"] == "visible"

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array the frame holds, by its name in ``arrays.npz`` (spot columns as ``spot_<column>``)."""
        out = {name: getattr(self, name) for name in REQUIRED_ARRAYS}
        out.update({f"spot_{k}": np.asarray(v) for k, v in self.spots.items()})
        out.update({name: getattr(self, name) for name in OPTIONAL_ARRAYS if getattr(self, name) is not None})
        return out

    def metadata(self) -> dict:
        """``frame.json``'s content."""
        return {"format": FRAME_FORMAT, "format_version": FRAME_VERSION, "channels": list(self.channels),
                "image_units": self.image_units, "image_shape": list(self.image.shape),
                "spot_columns": list(self.spots), "calibration": self.calibration, "record": self.record}


def _write_csv(path: Path, table: dict[str, np.ndarray]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(table)
        for row in zip(*table.values(), strict=True):
            writer.writerow([f"{v:.6f}" if isinstance(v, (float, np.floating)) else v for v in row])


#: zlib level of arrays.npz. Measured on an 8-band heart phantom frame with the sensor (1024 x 768, 14
#: arrays, 75 MB raw): level 1 writes it in 0.7 s to 15.2 MB, numpy's savez_compressed (level 6)
#: in 4.6 s to 14.4 MB (benchmarks/frame_cost.py): 6.5x the time for 5 % less disk. The members are
#: deflated on every core (slio.npz): 0.28 s on 2 cores where zipfile took 0.51 s, the same arrays.
NPZ_DEFLATE_LEVEL = 1


def save_frame(frame: Frame, out_dir: str | Path, *, overwrite: bool = False,
               extra_files: dict[str, Callable[[Path], None]] | None = None) -> Path:
    """Write ``frame`` to ``out_dir`` atomically (slio.atomic.write_dir_atomic).

    ``extra_files``: name -> writer(path) for additional files (previews, meshes).
    """
    def write(tmp: Path) -> None:
        write_npz(tmp / "arrays.npz", frame.arrays(), level=NPZ_DEFLATE_LEVEL)
        (tmp / "frame.json").write_text(json.dumps(frame.metadata(), indent=1))
        _write_csv(tmp / "spots.csv", frame.spots)
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)

    return write_dir_atomic(out_dir, write, overwrite=overwrite)


class FrameDirectory:
    """An open frame directory: ``meta`` (frame.json, format and version checked) and its arrays,
    read on demand by name (``array``, ``has``; arrays.npz is opened on first use). Use as a context
    manager, or call ``close``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.meta_path, self.npz_path = self.path / "frame.json", self.path / "arrays.npz"
        if not self.path.is_dir():
            raise FrameFormatError(f"{self.path}: not a directory (expected a frame directory with frame.json "
                                   f"and arrays.npz)")
        meta = read_json(self.meta_path, error=FrameFormatError,
                         not_found=f"not found (is {self.path} a frame directory?)")
        if not isinstance(meta, dict) or meta.get("format") != FRAME_FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise FrameFormatError(f"{self.meta_path}: format: expected {FRAME_FORMAT!r}, got {got!r}")
        if meta.get("format_version") != FRAME_VERSION:
            raise FrameFormatError(f"{self.meta_path}: format_version: expected {FRAME_VERSION}, "
                                   f"got {meta.get('format_version')!r}")
        channels = meta.get("channels")
        if not isinstance(channels, list) or not channels or not all(isinstance(c, str) for c in channels):
            raise FrameFormatError(f"{self.meta_path}: channels: expected a non-empty list of channel names")
        self.meta = meta
        self._arrays = None

    def _archive(self):
        """arrays.npz, opened on first use (frame.json alone is enough for the record)."""
        if self._arrays is None:
            if not self.npz_path.is_file():
                raise FrameFormatError(f"{self.npz_path}: not found")
            try:
                self._arrays = np.load(self.npz_path, allow_pickle=False)
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                raise FrameFormatError(f"{self.npz_path}: not a readable npz archive ({exc})") from None
        return self._arrays

    @property
    def files(self) -> frozenset[str]:
        """The names of the arrays in arrays.npz."""
        return frozenset(self._archive().files)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.meta["channels"])

    @property
    def record(self) -> dict:
        return self.meta.get("record") or {}

    def has(self, name: str) -> bool:
        return name in self.files

    def array(self, name: str) -> np.ndarray:
        """The member ``name`` of arrays.npz; FrameFormatError naming it when missing or unreadable."""
        if name not in self.files:
            raise FrameFormatError(f"{self.npz_path}: {name}: missing")
        try:
            return self._archive()[name]
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise FrameFormatError(f"{self.npz_path}: {name}: unreadable ({exc})") from None

    def spot_columns(self) -> list[str]:
        """The per-fibre truth columns present (frame.json's ``spot_columns``, else the ``spot_*`` members)."""
        cols = self.meta.get("spot_columns") or [f[5:] for f in sorted(self.files) if f.startswith("spot_")]
        return [c for c in cols if f"spot_{c}" in self.files]

    def close(self) -> None:
        if self._arrays is not None:
            self._arrays.close()

    def __enter__(self) -> FrameDirectory:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def is_frame_dir(path: str | Path) -> bool:
    """Whether ``path`` is a frame directory this project wrote (its frame.json says format slsim-frame):
    what ``--force`` may replace."""
    try:
        meta = json.loads((Path(path) / "frame.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FRAME_FORMAT


def load_frame(path: str | Path) -> Frame:
    """Open a whole frame directory written by ``save_frame`` (or by ``slsim render``)."""
    with FrameDirectory(path) as fd:
        meta = fd.meta
        for key in ("spot_columns", "calibration", "record", "image_units"):
            if key not in meta:
                raise FrameFormatError(f"{fd.meta_path}: {key}: missing")
        spots = {k: fd.array(f"spot_{k}") for k in meta["spot_columns"]}
        optional = {name: fd.array(name) for name in OPTIONAL_ARRAYS if fd.has(name)}
        return Frame(image=fd.array("image"), channels=fd.channels, depth_mm=fd.array("depth_mm"),
                     normal=fd.array("normal"), label=fd.array("label"), spots=spots,
                     calibration=meta["calibration"], record=meta["record"], image_units=meta["image_units"],
                     **optional)
