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
                           band_spot_status, band_label (as slsim.frame describes them);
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

Execution (``run_sweep``, ``slsim dataset``): one task per frame; each worker renders its frame
and writes it to the store itself (a shared file system is assumed), so there is no shared file
that parallel writers rewrite; the driver only consolidates the manifest at the end. A frame is
a pure function of (sweep, index), so any order and any number of workers give the same store.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import multiprocessing
import os
import platform
import resource
import shutil
import sys
import time
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Sequence, TextIO

import numpy as np

from slsim.config import ConfigError
from slsim.frame import OPTIONAL_ARRAYS, Frame, write_file_atomic

if TYPE_CHECKING:
    from slsim.sweep import Sweep

DATASET_FORMAT = "slsim-dataset"
DATASET_VERSION = 1
FRAME_ARRAYS = ("image", "depth_mm", "normal", "label", *OPTIONAL_ARRAYS)
LOCAL_DASK = "local-dask"  # --scheduler value that starts a dask.distributed LocalCluster
_GROUPS = ("frames", "failed", "partial")
_UNHASHED_ATTRIBUTES = ("checksums", "run")  # differ between runs of the same frame (or hold the hashes)
#: progress callback: (frames finished this run, of which failed, frames to render this run, seconds)
RunProgress = Callable[[int, int, int, float], None]


class DatasetError(RuntimeError):
    """A run that could not finish (a worker process died, the scheduler went away): resume it."""


# ------------------------------------------------------------------------------------------------
# Names, checksums, small files
# ------------------------------------------------------------------------------------------------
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


def _attributes_digest(attrs: dict) -> str:
    return _json_digest({k: v for k, v in attrs.items() if k not in _UNHASHED_ATTRIBUTES})


def _frame_digest(checksums: dict[str, str]) -> str:
    """One checksum per frame (the manifest's): over the per-array and attribute checksums."""
    return _json_digest(checksums)


def _read_attributes(group_dir: Path) -> dict:
    """A group's attributes read straight from its zarr.json (no zarr import needed)."""
    return json.loads((group_dir / "zarr.json").read_text()).get("attributes", {})


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------------------
# Rendering one frame (runs in the workers)
# ------------------------------------------------------------------------------------------------
_worker_threads: int | None = None


def _prepare_worker(threads: int | None) -> None:
    """Choose the Mitsuba variant in this process (once) and set its render thread count."""
    global _worker_threads
    from slsim import backend
    from slsim import sensor as sensor_model

    backend.select_variant()  # the variant is per process: each worker sets it itself
    if threads is not None and threads != _worker_threads:
        import drjit as dr

        dr.set_thread_count(threads)
        sensor_model.THREADS = threads
        _worker_threads = threads


@lru_cache(maxsize=8)
def _projector(config):
    from slsim.projector import Projector

    return Projector(config)


def render_config(config: dict, *, source: str) -> Frame:
    """Render the frame of a configuration from ``slsim.sweep.frame_config`` (``source`` names it in errors)."""
    from slsim.pipeline import make_frame
    from slsim.sweep import frame_inputs

    inputs = frame_inputs(config, source=source)
    return make_frame(inputs.scene, inputs.camera, inputs.filter_set, _projector(inputs.projector),
                      inputs.settings, capture=inputs.capture, sensor=inputs.sensor, exposure_s=inputs.exposure_s)


def render_frame(sweep: Sweep, index: int) -> Frame:
    """Frame ``index`` of ``sweep``, rendered in this process: equal to the store's frame ``index``."""
    from slsim.sweep import frame_config

    config = frame_config(sweep, index)
    return render_config(config, source=_frame_source(config))


def _frame_source(config: dict) -> str:
    return f"frame {config['index']}"


def _frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Store path -> array for everything a frame holds (strings as variable-length UTF-8)."""
    arrays = {name: getattr(frame, name) for name in FRAME_ARRAYS if getattr(frame, name) is not None}
    for column, values in frame.spots.items():
        values = np.asarray(values)
        arrays[f"spots/{column}"] = values.astype(np.dtypes.StringDType()) if values.dtype.kind == "U" else values
    return arrays


def _write_group(store: Path, kind: str, name: str, attrs: dict, arrays: dict[str, np.ndarray],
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


class _Timer:
    """A task's timings for ``attrs["run"]``: wall seconds to the rendered frame and in all, and the
    CPU seconds of the whole worker process (all its threads) spent on the task."""

    def __init__(self):
        self.started_s, self.started_cpu_s, self.rendered_s = time.time(), time.process_time(), None

    def rendered(self) -> None:
        self.rendered_s = time.time()

    def __call__(self) -> dict:
        now = time.time()
        return {"host": platform.node(), "pid": os.getpid(),
                "started_utc": datetime.datetime.fromtimestamp(self.started_s, datetime.timezone.utc).isoformat(
                    timespec="milliseconds"),
                "started_unix_s": self.started_s, "seconds": now - self.started_s,
                "render_seconds": None if self.rendered_s is None else self.rendered_s - self.started_s,
                "cpu_seconds": time.process_time() - self.started_cpu_s,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def render_task(sweep: Sweep, store: str, index: int, threads: int | None = None) -> dict:
    """Render frame ``index`` and write it to ``store`` (frames/ when whole, else failed/ with the error).

    The unit of work of a run: never raises for a frame that fails; returns
    {"index", "name", "status": "complete" | "failed", "error"}.
    """
    from slsim.sweep import frame_config

    timer = _Timer()
    store_path = Path(store)
    name = frame_name(index, sweep.frames)
    config = None
    try:
        _prepare_worker(threads)
        config = frame_config(sweep, index)
        frame = render_config(config, source=_frame_source(config))
        timer.rendered()
        arrays = _frame_arrays(frame)
        attrs = {"index": index, "name": name, "config": config, "record": frame.record,
                 "calibration": frame.calibration, "channels": list(frame.channels), "image_units": frame.image_units,
                 "spot_columns": list(frame.spots)}
        checksums = {path: array_digest(array) for path, array in arrays.items()}
        checksums["attributes"] = _attributes_digest(attrs)
        _write_group(store_path, "frames", name, {**attrs, "checksums": checksums}, arrays, timer)
        shutil.rmtree(store_path / "failed" / name, ignore_errors=True)  # from an earlier run
        return {"index": index, "name": name, "status": "complete", "error": None}
    except Exception as exc:  # the frame fails, the run goes on
        error = f"{type(exc).__name__}: {exc}"
        record_failure(store_path, name, index, error, traceback.format_exc(), config, timer)
        return {"index": index, "name": name, "status": "failed", "error": error}


def record_failure(store: Path, name: str, index: int, error: str, trace: str, config: dict | None,
                   run: Callable[[], dict | None] = lambda: None) -> None:
    """Write ``failed/name`` (atomically) with the error, its traceback and the frame's configuration."""
    _write_group(store, "failed", name, {"index": index, "name": name, "status": "failed", "error": error,
                                         "traceback": trace, "config": config}, {}, run)


# ------------------------------------------------------------------------------------------------
# The run (driver)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSummary:
    """Outcome of ``run_sweep``: frame counts over the whole store, and what this run did."""

    store: Path
    frames_total: int
    complete: int
    failed: dict[int, str]           # index -> error
    missing: tuple[int, ...]         # neither complete nor failed (an interrupted run)
    rendered: int                    # frames this run finished (complete or failed)
    seconds: float
    interrupted: str | None = None   # why the run stopped early (resume it), else None


def _versions() -> dict:
    from slsim.pipeline import _versions as renderer_versions

    found = renderer_versions()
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
        "sweep_fingerprint": sweep.fingerprint, "sweep_source": sweep.source, "versions": _versions(),
        "created_utc": _utc_now(), "manifest": None})
    for name in _GROUPS:
        root.create_group(name)


def _dataset_attributes(store: Path) -> dict:
    """Root attributes of an slsim dataset; ConfigError naming the store when it is not one."""
    try:
        attrs = _read_attributes(store)
    except FileNotFoundError:
        raise ConfigError(f"{store}: not an slsim dataset (no zarr.json)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{store}/zarr.json: not valid JSON ({exc})") from None
    if attrs.get("format") != DATASET_FORMAT:
        raise ConfigError(f"{store}: format: expected {DATASET_FORMAT!r}, got {attrs.get('format')!r}")
    if attrs.get("format_version") != DATASET_VERSION:
        raise ConfigError(f"{store}: format_version: expected {DATASET_VERSION}, got {attrs.get('format_version')!r}")
    return attrs


def _check_store(store: Path, sweep: Sweep, *, resume: bool, force: bool) -> bool:
    """Refuse a store the run must not touch (ConfigError); True when the run resumes it."""
    if resume and force:
        raise ConfigError("--resume and --force: choose one (resume keeps the complete frames, force deletes them)")
    if not store.exists():
        return False
    if resume:
        attrs = _dataset_attributes(store)
        if attrs["sweep_fingerprint"] != sweep.fingerprint:
            raise ConfigError(f"{store}: was made by another sweep ({attrs.get('sweep_source')}, "
                              f"{attrs['sweep']['name']!r}); resume it with that sweep, or use --force to start over")
        return True
    if not force:
        raise ConfigError(f"{store}: already exists (use --resume to finish it, or --force to replace it)")
    if any(store.iterdir()):
        _dataset_attributes(store)  # never delete a directory that is not a dataset
    return False


def _prepare_store(store: Path, sweep: Sweep, *, resuming: bool) -> list[int]:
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
                             "sha256": _frame_digest(_read_attributes(store / "frames" / name)["checksums"])}
            shutil.rmtree(store / "failed" / name, ignore_errors=True)  # superseded by a later success
        elif (store / "failed" / name).is_dir():
            entries[name] = {"status": "failed", "error": _read_attributes(store / "failed" / name)["error"]}
            failed += 1
        else:
            missing.append(index)
    manifest = {"frames_total": frames_total, "complete": len(entries) - failed, "failed": failed,
                "missing": missing, "updated_utc": _utc_now(), "frames": entries}
    meta["attributes"]["manifest"] = manifest
    write_file_atomic(path, json.dumps(meta, indent=1))
    return manifest


def run_sweep(sweep: Sweep, store: str | Path, *, workers: int = 1, scheduler: str | None = None,
              threads_per_worker: int | None = None, resume: bool = False, force: bool = False,
              progress: RunProgress | None = None) -> RunSummary:
    """Render every frame of ``sweep`` into the Zarr store ``store``.

    ``workers``: local worker processes (or LocalCluster workers). ``scheduler``: None for a local
    process pool, ``"local-dask"`` for a dask.distributed LocalCluster, or the address of an
    existing Dask scheduler (whose workers should run one task at a time, ``--nthreads 1``).
    ``threads_per_worker``: render threads of each worker (default: cores / workers locally, the
    renderer's default on a remote cluster). ``resume``: render only the frames not complete
    (failed ones again). ``force``: replace an existing store. Never raises for a failing frame;
    a run that stops early (a worker died, Ctrl-C) still consolidates the manifest.
    """
    store = Path(store)
    if workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, got {workers}")
    resuming = _check_store(store, sweep, resume=resume, force=force)
    if threads_per_worker is None and scheduler in (None, LOCAL_DASK):
        threads_per_worker = max(1, (os.cpu_count() or 1) // workers)
    started = time.monotonic()
    counts = {"done": 0, "failed": 0}
    todo: list[int] = []

    def on_result(result: dict) -> None:
        counts["done"] += 1
        counts["failed"] += result["status"] == "failed"
        if progress is not None:
            progress(counts["done"], counts["failed"], len(todo), time.monotonic() - started)

    interrupted = None
    with contextlib.ExitStack() as stack:  # a bad scheduler address fails before the store is touched
        client = None if scheduler is None else stack.enter_context(_dask_client(scheduler, workers))
        todo = _prepare_store(store, sweep, resuming=resuming)
        try:
            if todo and client is None:
                _run_local(sweep, store, todo, workers, threads_per_worker, on_result)
            elif todo:
                _run_dask(client, sweep, store, todo, threads_per_worker, on_result)
        except DatasetError as exc:
            interrupted = str(exc)
        finally:
            manifest = consolidate(store)
    failed = {int(name): entry["error"] for name, entry in manifest["frames"].items() if entry["status"] == "failed"}
    return RunSummary(store=store, frames_total=sweep.frames, complete=manifest["complete"], failed=failed,
                      missing=tuple(manifest["missing"]), rendered=counts["done"],
                      seconds=time.monotonic() - started, interrupted=interrupted)


_pool_job: tuple | None = None  # (sweep, store, threads) of this pool worker process


def _init_pool_worker(sweep: Sweep, store: str, threads: int | None) -> None:
    global _pool_job
    _pool_job = (sweep, store, threads)


def _pool_task(index: int) -> dict:
    sweep, store, threads = _pool_job
    return render_task(sweep, store, index, threads)


def _run_local(sweep: Sweep, store: Path, todo: list[int], workers: int, threads: int | None,
               on_result: Callable[[dict], None]) -> None:
    # spawn, not fork: drjit's thread pools do not survive a fork; each worker selects its variant
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_pool_worker,
                             initargs=(sweep, str(store), threads)) as pool:
        futures = {pool.submit(_pool_task, index): index for index in todo}
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except BrokenProcessPool:
                    raise
                except Exception as exc:  # render_task itself raised: it could not write to the store
                    result = _task_error(sweep, store, futures[future], exc)
                on_result(result)
        except BrokenProcessPool as exc:
            raise DatasetError(f"a worker process died ({exc})") from None
        finally:
            for future in futures:
                future.cancel()


def _task_error(sweep: Sweep, store: Path, index: int, exc: BaseException) -> dict:
    """Record, from the driver, a task that did not return (its worker died, or the store was not
    writable there); a store the driver cannot write either stops the run."""
    from slsim.sweep import frame_config

    error = f"{type(exc).__name__}: {exc}"
    try:
        record_failure(store, frame_name(index, sweep.frames), index, error, "", frame_config(sweep, index))
    except OSError as write_error:
        raise DatasetError(f"cannot write to the store ({write_error})") from None
    return {"index": index, "name": frame_name(index, sweep.frames), "status": "failed", "error": error}


@contextlib.contextmanager
def _dask_client(scheduler: str, workers: int) -> Iterator:
    """A dask.distributed Client of an existing scheduler, or of a LocalCluster (``"local-dask"``)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--scheduler: needs dask.distributed (pip install 'dask[distributed]')") from None
    if scheduler == LOCAL_DASK:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=15)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler: cannot connect to {scheduler!r} ({exc})") from None
    with client:
        yield client


def _run_dask(client, sweep: Sweep, store: Path, todo: list[int], threads: int | None,
              on_result: Callable[[dict], None]) -> None:
    from distributed import as_completed as dask_as_completed

    shared = client.scatter(sweep, broadcast=True)
    run = uuid.uuid4().hex[:8]
    futures = [client.submit(render_task, shared, str(store), index, threads, key=f"slsim-frame-{run}-{index}",
                             pure=False) for index in todo]
    index_of = {future.key: index for future, index in zip(futures, todo, strict=True)}
    try:
        for future in dask_as_completed(futures):
            try:
                result = future.result()
            except OSError:
                raise
            except Exception as exc:  # its worker died too often (KilledWorker), or no store there
                result = _task_error(sweep, store, index_of[future.key], exc)
            on_result(result)
    except OSError as exc:  # the scheduler went away
        raise DatasetError(f"lost the Dask scheduler ({exc})") from None
    finally:
        client.cancel(futures)


class ProgressLine:
    """Progress on one stderr line: ``37/100 frames  2.41 frames/s  ETA 26 s  (1 failed)``.

    Rewritten in place on a terminal; elsewhere (logs) a new line at most every ``every_s`` seconds.
    """

    def __init__(self, stream: TextIO = sys.stderr, *, every_s: float = 5.0):
        self.stream, self.every_s, self.last_s = stream, every_s, -np.inf
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def __call__(self, done: int, failed: int, total: int, elapsed_s: float) -> None:
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        text = (f"{done}/{total} frames  {rate:.2f} frames/s  ETA {_duration(eta)}"
                + (f"  ({failed} failed)" if failed else ""))
        if self.tty:
            self.stream.write(f"\r{text:<60}" + ("\n" if done == total else ""))
        elif done == total or elapsed_s - self.last_s >= self.every_s:
            self.stream.write(text + "\n")
            self.last_s = elapsed_s
        self.stream.flush()


def _duration(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


# ------------------------------------------------------------------------------------------------
# Verification
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VerifyReport:
    """``verify``: what was checked, and every problem by frame name."""

    frames_total: int
    complete: int
    failed: dict[str, str]                                    # name -> recorded error
    missing: tuple[str, ...]                                  # neither complete nor failed
    mismatched: dict[str, str] = field(default_factory=dict)  # name -> what differs
    leftovers: tuple[str, ...] = ()                           # partial/ entries (an interrupted run)

    @property
    def ok(self) -> bool:
        """No frame missing, no checksum mismatch (recorded failures are not errors of the store)."""
        return not self.missing and not self.mismatched


def verify(store: str | Path) -> VerifyReport:
    """Recompute the checksum of every array (and the attributes) of every frame and compare them
    with the frame's own record and the manifest; report missing frames."""
    import zarr

    store = Path(store)
    attrs = _dataset_attributes(store)
    frames_total = attrs["sweep"]["frames"]
    manifest = (attrs.get("manifest") or {}).get("frames", {})
    root = zarr.open_group(store, mode="r")
    failed, missing, mismatched, complete = {}, [], {}, 0
    names = {frame_name(i, frames_total) for i in range(frames_total)}
    for index in range(frames_total):
        name = frame_name(index, frames_total)
        if (store / "frames" / name).is_dir():
            problem = _check_frame(root, store, name, manifest.get(name))
            if problem:
                mismatched[name] = problem
            else:
                complete += 1
        elif (store / "failed" / name).is_dir():
            failed[name] = _read_attributes(store / "failed" / name)["error"]
        else:
            missing.append(name)
    for stray in sorted(p.name for p in (store / "frames").iterdir() if p.is_dir() and p.name not in names):
        mismatched[stray] = "not a frame of this sweep"
    leftovers = tuple(sorted(p.name for p in (store / "partial").iterdir() if p.name != "zarr.json"))
    return VerifyReport(frames_total=frames_total, complete=complete, failed=failed, missing=tuple(missing),
                        mismatched=mismatched, leftovers=leftovers)


def _check_frame(root, store: Path, name: str, entry: dict | None) -> str | None:
    """What is wrong with a stored frame, or None."""
    try:
        group = root[f"frames/{name}"]
        attrs = group.attrs.asdict()
        expected = dict(attrs["checksums"])
        if _attributes_digest(attrs) != expected.pop("attributes"):
            return "attributes differ from their checksum"
        for path, digest in expected.items():
            if array_digest(group[path][...]) != digest:
                return f"array {path}: checksum mismatch"
        stored = set(group.array_keys()) | {f"spots/{n}" for n in group["spots"].array_keys()}
        if stored != set(expected):
            return f"arrays without a checksum: {sorted(stored - set(expected))}"
    except Exception as exc:  # unreadable chunk or metadata
        return f"unreadable ({type(exc).__name__}: {exc})"
    if entry is not None and entry.get("sha256") != _frame_digest(attrs["checksums"]):
        return "frame checksum differs from the manifest"
    return None


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------
class Dataset:
    """A dataset store opened for reading: ``len``, indexing and iteration give ``slsim.Frame``s.

    Position k is the k-th complete frame in sweep order (``indices[k]`` is its sweep index);
    ``frame.record["dataset"]`` holds the sweep name, the index and the frame's configuration.
    Picklable (PyTorch DataLoader workers reopen the store).
    """

    def __init__(self, store: str | Path):
        self.store = Path(store)
        attrs = _dataset_attributes(self.store)
        self.sweep: dict = attrs["sweep"]
        self.manifest: dict | None = attrs.get("manifest")
        self.versions: dict = attrs["versions"]
        total = self.sweep["frames"]
        present = {p.name for p in (self.store / "frames").iterdir() if p.is_dir()}
        self.indices = np.array([i for i in range(total) if frame_name(i, total) in present], dtype=np.int64)
        self._names = [frame_name(int(i), total) for i in self.indices]
        self._root = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_root": None}

    @property
    def failed(self) -> dict[int, str]:
        """Sweep index -> error of each frame that failed."""
        return {int(p.name): _read_attributes(p)["error"] for p in sorted((self.store / "failed").iterdir())
                if p.is_dir()}

    def _group(self, position: int):
        if self._root is None:
            import zarr

            self._root = zarr.open_group(self.store, mode="r")
        return self._root[f"frames/{self._names[position]}"]

    def _position(self, position: int) -> int:
        if not -len(self) <= position < len(self):
            raise IndexError(f"dataset position {position} outside 0..{len(self) - 1}")
        return position % len(self)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, position: int) -> Frame:
        group = self._group(self._position(position))
        attrs = group.attrs.asdict()
        arrays = {path: _read(group, path) for path in attrs["checksums"] if path != "attributes"}
        spots = {column: arrays.pop(f"spots/{column}") for column in attrs["spot_columns"]}
        record = {**attrs["record"], "dataset": {"sweep": self.sweep["name"], "index": attrs["index"],
                                                 "config": attrs["config"]}}
        return Frame(channels=tuple(attrs["channels"]), spots=spots, calibration=attrs["calibration"], record=record,
                     image_units=attrs["image_units"], **arrays)

    def __iter__(self) -> Iterator[Frame]:
        for position in range(len(self)):
            yield self[position]

    def read(self, position: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """The arrays ``keys`` (store paths: "image", "label", "spots/u_px", ...) of one frame."""
        group = self._group(self._position(position))
        return {key: _read(group, key) for key in keys}

    def batches(self, batch_size: int, *, keys: Sequence[str] = ("image", "label"), shuffle: bool = False,
                seed: int = 0, drop_last: bool = False) -> Iterator[dict[str, np.ndarray]]:
        """Dicts of stacked arrays: ``"index"`` (B,) sweep indices and each key (B, ...) (e.g. image
        (B, H, W, C) float32). ``shuffle``: a permutation drawn from ``seed``. Framework-agnostic:
        ``torch.from_numpy(batch["image"])`` in a training loop. Frames of a batch must agree in
        shape (a sweep over several cameras: batch per camera, or choose keys that agree)."""
        if batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size}")
        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        for start in range(0, len(order), batch_size):
            chunk = order[start:start + batch_size]
            if drop_last and len(chunk) < batch_size:
                return
            items = [self.read(int(k), keys) for k in chunk]
            batch = {"index": self.indices[chunk]}
            for key in keys:
                shapes = {item[key].shape for item in items}
                if len(shapes) > 1:
                    raise ValueError(f"batches: key {key!r}: frames of one batch differ in shape {sorted(shapes)}")
                batch[key] = np.stack([item[key] for item in items])
            yield batch

    def __repr__(self) -> str:
        return (f"Dataset({str(self.store)!r}: {len(self)} of {self.sweep['frames']} frames complete, "
                f"sweep {self.sweep['name']!r})")


def _read(group, path: str) -> np.ndarray:
    values = group[path][...]
    return np.array(values.tolist(), dtype=str) if values.dtype.kind == "T" else values


def open_dataset(store: str | Path) -> Dataset:
    """Open a dataset store written by ``slsim dataset`` (see the module docstring for its layout)."""
    return Dataset(store)
