"""Labelled datasets at scale: a sweep rendered into a Zarr v3 store, by local processes or a Dask cluster.

Store layout (format "slsim-dataset", version 1; a Zarr v3 directory store)::

    STORE/zarr.json        root group; attributes: format, format_version, sweep (everything that
                           determines the frames, base scene tables included), sweep_fingerprint,
                           versions, manifest (consolidated at the end of every run: frames_total,
                           complete, failed, missing indices, and per frame {"status": "complete",
                           "sha256": ...} or {"status": "failed", "error": ...})
    STORE/frames/000042/   one group per complete frame (written under partial/, renamed into place
                           when whole: a frame that is here is complete). Arrays, one chunk each,
                           Blosc-zstd compressed: image (H, W, C) float32, depth_mm (H, W) float32,
                           normal (H, W, 3) float32, label (H, W) int16, and when present raw_dn,
                           image_dn (uint16), exposure_s, band_time_s, band_spot_uv_px,
                           band_spot_status, band_label (as slio.frame describes them);
                           spots/<column> (127,) the per-spot truth, one array per column (fibre_id,
                           centre_wavelength_nm, x_mm, u_px, status (strings), ...). Attributes:
                           config (the frame's sampled configuration: slsim.sweep.frame_config),
                           record (renders the frame again: slsim.pipeline.render_record),
                           calibration, channels, image_units, spot_columns, checksums (sha256 of
                           each array's values and of the attributes), run (host, pid,
                           seconds, render_seconds, cpu_seconds, peak_rss_mb of the worker)
    STORE/failed/000042/   a frame whose rendering raised: attributes error, traceback, config
    STORE/partial/         frames being written (removed by --resume)

Frame names have 6 digits (more for sweeps of >= 10^6 frames). Reading needs zarr alone, no slsim::

    import zarr
    root = zarr.open_group("STORE", mode="r")
    names = sorted(root["frames"].group_keys())     # complete frames: "000000", "000001", ...
    frame = root["frames"][names[0]]
    image = frame["image"][...]                     # (H, W, C) float32
    u_px = frame["spots/u_px"][...]                 # (127,) per-spot truth
    config = frame.attrs["config"]                  # what was sampled for this frame
    root.attrs["manifest"]["frames"]["000042"]      # status, checksum or error

With slsim: ``open_dataset(STORE)`` (indexing, iteration, ``batches`` of stacked numpy arrays).

This module owns the store's format: names, checksums, creating, checking and consolidating a
store, and writing one frame's group atomically (under partial/, renamed into place).
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from slio.atomic import write_file_atomic
from slio.frame import OPTIONAL_ARRAYS, Frame
from slio.validate import ConfigError

if TYPE_CHECKING:
    from slsim.sweep import Sweep

DATASET_FORMAT = "slsim-dataset"


DATASET_VERSION = 1


FRAME_ARRAYS = ("image", "depth_mm", "normal", "label", *OPTIONAL_ARRAYS)


GROUPS = ("frames", "failed", "partial")


UNHASHED_ATTRIBUTES = ("checksums", "run")  # differ between runs of the same frame (or hold the hashes)


class DatasetError(RuntimeError):
    """A run that could not finish (a worker process died, the scheduler went away): resume it."""


def frame_name(index: int, frames: int) -> str:
    """Group name of frame ``index`` in a sweep of ``frames`` frames: 6 digits, more when needed."""
    return f"{index:0{max(6, len(str(frames - 1)))}d}"


def array_digest(array: np.ndarray) -> str:
    """sha256 of an array's dtype, shape and values (strings as UTF-8), independent of storage."""
    a = np.asarray(array)
    h = hashlib.sha256()
    if a.dtype.kind in "USTO":
        h.update(f"str{a.shape}".encode())
        h.update("\0".join(str(v) for v in a.ravel()).encode())
    else:
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def attributes_digest(attrs: dict) -> str:
    return _json_digest({k: v for k, v in attrs.items() if k not in UNHASHED_ATTRIBUTES})


def frame_digest(checksums: dict[str, str]) -> str:
    """One checksum per frame (the manifest's): over the per-array and attribute checksums."""
    return _json_digest(checksums)


def read_attributes(group_dir: Path) -> dict:
    """A group's attributes read straight from its zarr.json (no zarr import needed)."""
    return json.loads((group_dir / "zarr.json").read_text()).get("attributes", {})


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Store path -> array for everything a frame holds (strings as variable-length UTF-8)."""
    arrays = {name: getattr(frame, name) for name in FRAME_ARRAYS if getattr(frame, name) is not None}
    for column, values in frame.spots.items():
        values = np.asarray(values)
        arrays[f"spots/{column}"] = values.astype(np.dtypes.StringDType()) if values.dtype.kind == "U" else values
    return arrays


def write_group(store: Path, kind: str, name: str, attrs: dict, arrays: dict[str, np.ndarray],
                 run: Callable[[], dict]) -> None:
    """Write ``kind/name`` (frames or failed) under partial/ and rename it into place when whole.

    The attributes are written last, with ``run()`` (the worker's timings) as ``attrs["run"]``.
    A frame that another attempt already completed is kept (frames are deterministic).
    """
    import zarr

    tmp = store / "partial" / f"{name}.{kind}.{os.getpid()}-{uuid.uuid4().hex[:8]}"
    target = store / kind / name
    try:
        group = zarr.open_group(tmp, mode="w-", zarr_format=3)
        if any(path.startswith("spots/") for path in arrays):
            group.create_group("spots")
        compressor = zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
        for path, array in arrays.items():
            group.create_array(path, data=array, chunks=tuple(max(1, n) for n in array.shape),
                               compressors=compressor)
        group.update_attributes({**attrs, "run": run()})
        if kind == "failed" and target.exists():
            shutil.rmtree(target)
        try:
            os.rename(tmp, target)
        except OSError:
            if kind != "frames" or not target.is_dir():
                raise
            shutil.rmtree(tmp)  # complete already (another attempt at the same frame)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def record_failure(store: Path, name: str, index: int, error: str, trace: str, config: dict | None,
                   run: Callable[[], dict | None] = lambda: None) -> None:
    """Write ``failed/name`` (atomically) with the error, its traceback and the frame's configuration."""
    write_group(store, "failed", name, {"index": index, "name": name, "status": "failed", "error": error,
                                         "traceback": trace, "config": config}, {}, run)


def store_versions() -> dict:
    from slsim.pipeline import package_versions

    found = package_versions()
    for name in ("zarr", "numcodecs"):
        found[name] = _package_version(name)
    return found


def _package_version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def _create_store(store: Path, sweep: Sweep) -> None:
    import zarr

    root = zarr.open_group(store, mode="w-", zarr_format=3, attributes={
        "format": DATASET_FORMAT, "format_version": DATASET_VERSION, "sweep": sweep.to_dict(),
        "sweep_fingerprint": sweep.fingerprint, "sweep_source": sweep.source, "versions": store_versions(),
        "created_utc": _utc_now(), "manifest": None})
    for name in GROUPS:
        root.create_group(name)


def dataset_attributes(store: Path) -> dict:
    """Root attributes of an slsim dataset; ConfigError naming the store when it is not one."""
    try:
        attrs = read_attributes(store)
    except FileNotFoundError:
        raise ConfigError(f"{store}: not an slsim dataset (no zarr.json)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{store}/zarr.json: not valid JSON ({exc})") from None
    if attrs.get("format") != DATASET_FORMAT:
        raise ConfigError(f"{store}: format: expected {DATASET_FORMAT!r}, got {attrs.get('format')!r}")
    if attrs.get("format_version") != DATASET_VERSION:
        raise ConfigError(f"{store}: format_version: expected {DATASET_VERSION}, got {attrs.get('format_version')!r}")
    return attrs


def check_store(store: Path, sweep: Sweep, *, resume: bool, force: bool) -> bool:
    """Refuse a store the run must not touch (ConfigError); True when the run resumes it."""
    if resume and force:
        raise ConfigError("--resume and --force: choose one (resume keeps the complete frames, force deletes them)")
    if not store.exists():
        return False
    if resume:
        attrs = dataset_attributes(store)
        if attrs["sweep_fingerprint"] != sweep.fingerprint:
            raise ConfigError(f"{store}: was made by another sweep ({attrs.get('sweep_source')}, "
                              f"{attrs['sweep']['name']!r}); resume it with that sweep, or use --force to start over")
        return True
    if not force:
        raise ConfigError(f"{store}: already exists (use --resume to finish it, or --force to replace it)")
    if any(store.iterdir()):
        dataset_attributes(store)  # never delete a directory that is not a dataset
    return False


def prepare_store(store: Path, sweep: Sweep, *, resuming: bool) -> list[int]:
    """Reopen (removing partial writes) or create (replacing) the store; return the frames to render."""
    if resuming:
        for leftover in (store / "partial").iterdir():
            if leftover.is_dir():  # an interrupted write
                shutil.rmtree(leftover, ignore_errors=True)
        return [i for i in range(sweep.frames) if not (store / "frames" / frame_name(i, sweep.frames)).is_dir()]
    if store.exists():
        shutil.rmtree(store)
    store.parent.mkdir(parents=True, exist_ok=True)
    _create_store(store, sweep)
    return list(range(sweep.frames))


def consolidate(store: str | Path) -> dict:
    """Rebuild the manifest from the frames and failure records and write it into the root
    attributes (atomically). Returns the manifest."""
    store = Path(store)
    path = store / "zarr.json"
    meta = json.loads(path.read_text())
    frames_total = meta["attributes"]["sweep"]["frames"]
    entries, missing, failed = {}, [], 0
    for index in range(frames_total):
        name = frame_name(index, frames_total)
        if (store / "frames" / name).is_dir():
            entries[name] = {"status": "complete",
                             "sha256": frame_digest(read_attributes(store / "frames" / name)["checksums"])}
            shutil.rmtree(store / "failed" / name, ignore_errors=True)  # superseded by a later success
        elif (store / "failed" / name).is_dir():
            entries[name] = {"status": "failed", "error": read_attributes(store / "failed" / name)["error"]}
            failed += 1
        else:
            missing.append(index)
    manifest = {"frames_total": frames_total, "complete": len(entries) - failed, "failed": failed,
                "missing": missing, "updated_utc": _utc_now(), "frames": entries}
    meta["attributes"]["manifest"] = manifest
    write_file_atomic(path, json.dumps(meta, indent=1))
    return manifest
