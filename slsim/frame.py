"""The labelled frame on disk: one directory, written atomically, opened with ``load_frame``.

Layout of a frame directory (format "slsim-frame", version 1)::

    frame.json   metadata: format/version, channel names and units, array shapes, the true
                 calibration, and the record (scene, camera, filter set, projector, render
                 settings, versions) that renders this frame again bit for bit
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

Nothing here imports Mitsuba: frames can be read anywhere numpy is.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

FRAME_FORMAT = "slsim-frame"
FRAME_VERSION = 1
RADIANCE_UNITS = "W mm^-2 sr^-1 (linear radiance integrated against each channel's response)"
ELECTRON_UNITS = "mean photo-electrons per pixel per exposure (noise-free)"
OPTIONAL_ARRAYS = ("band_time_s", "band_spot_uv_px", "band_spot_status", "band_label", "raw_dn", "image_dn",
                   "exposure_s", "white_image", "white_image_dn")


class FrameFormatError(ValueError):
    """A directory that is not a readable slsim frame; the message names the file and field."""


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


def _write_csv(path: Path, table: dict[str, np.ndarray]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(table)
        for row in zip(*table.values(), strict=True):
            writer.writerow([f"{v:.6f}" if isinstance(v, (float, np.floating)) else v for v in row])


def write_file_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (temporary file in the same directory, then os.replace), so a
    reader never sees it half-written and a failed write leaves the old file intact."""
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


def write_dir_atomic(out_dir: str | Path, writer: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Create ``out_dir`` atomically: ``writer(tmp)`` fills a temporary sibling directory, which is
    renamed into place only when complete, so a failure never leaves a partial directory (and an
    existing ``out_dir``, replaced only when ``overwrite``, survives a failed write intact)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists (use overwrite / --force to replace it)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        writer(tmp)
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def save_frame(frame: Frame, out_dir: str | Path, *, overwrite: bool = False,
               extra_files: dict[str, Callable[[Path], None]] | None = None) -> Path:
    """Write ``frame`` to ``out_dir`` atomically (``write_dir_atomic``).

    ``extra_files``: name -> writer(path) for additional files (previews, meshes).
    """
    def write(tmp: Path) -> None:
        arrays = {"image": frame.image, "depth_mm": frame.depth_mm, "normal": frame.normal,
                  "label": frame.label}
        arrays.update({f"spot_{k}": np.asarray(v) for k, v in frame.spots.items()})
        arrays.update({name: getattr(frame, name) for name in OPTIONAL_ARRAYS if getattr(frame, name) is not None})
        np.savez_compressed(tmp / "arrays.npz", **arrays)
        meta = {"format": FRAME_FORMAT, "format_version": FRAME_VERSION, "channels": list(frame.channels),
                "image_units": frame.image_units, "image_shape": list(frame.image.shape),
                "spot_columns": list(frame.spots), "calibration": frame.calibration, "record": frame.record}
        (tmp / "frame.json").write_text(json.dumps(meta, indent=1))
        _write_csv(tmp / "spots.csv", frame.spots)
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)

    return write_dir_atomic(out_dir, write, overwrite=overwrite)


def load_frame(path: str | Path) -> Frame:
    """Open a frame directory written by ``save_frame`` (or by ``slsim render``)."""
    path = Path(path)
    meta_path = path / "frame.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError as exc:
        raise FrameFormatError(f"{meta_path}: not found (is {path} a frame directory?)") from exc
    except json.JSONDecodeError as exc:
        raise FrameFormatError(f"{meta_path}: not valid JSON ({exc})") from exc
    if meta.get("format") != FRAME_FORMAT:
        raise FrameFormatError(f"{meta_path}: format: expected {FRAME_FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("format_version") != FRAME_VERSION:
        raise FrameFormatError(f"{meta_path}: format_version: expected {FRAME_VERSION}, "
                               f"got {meta.get('format_version')!r}")
    with np.load(path / "arrays.npz", allow_pickle=False) as arrays:
        spots = {k: arrays[f"spot_{k}"] for k in meta["spot_columns"]}
        optional = {name: arrays[name] for name in OPTIONAL_ARRAYS if name in arrays.files}
        return Frame(image=arrays["image"], channels=tuple(meta["channels"]), depth_mm=arrays["depth_mm"],
                     normal=arrays["normal"], label=arrays["label"], spots=spots,
                     calibration=meta["calibration"], record=meta["record"], image_units=meta["image_units"],
                     **optional)
