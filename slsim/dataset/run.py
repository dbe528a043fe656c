"""Rendering a sweep into a store: one task per frame, on a local process pool or a Dask cluster.

Execution (``run_sweep``, ``slsim dataset``): one task per frame; each worker renders its frame
and writes it to the store itself (a shared file system is assumed), so there is no shared file
that parallel writers rewrite; the driver only consolidates the manifest at the end. A frame is
a pure function of (sweep, index), so any order and any number of workers give the same store.
"""
from __future__ import annotations

import contextlib
import datetime
import multiprocessing
import os
import platform
import resource
import shutil
import time
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

from slio.frame import Frame
from slio.progress import Progress
from slio.validate import ConfigError
from slsim.dataset.store import (DatasetError, array_digest, attributes_digest, check_store, consolidate,
                                 frame_arrays, frame_name, lock_store, prepare_store, record_failure, write_group)

if TYPE_CHECKING:
    from slsim.sweep import Sweep

LOCAL_DASK = "local-dask"  # --scheduler value that starts a dask.distributed LocalCluster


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


def render_config(config: dict, *, source: str) -> Frame:
    """Render the frame of a configuration from ``slsim.sweep.frame_config`` (``source`` names it in errors)."""
    from slsim.pipeline import make_frame
    from slsim.sweep import frame_spec_of

    return make_frame(frame_spec_of(config, source=source))


def render_frame(sweep: Sweep, index: int) -> Frame:
    """Frame ``index`` of ``sweep``, rendered in this process: equal to the store's frame ``index``."""
    from slsim.sweep import frame_config

    config = frame_config(sweep, index)
    return render_config(config, source=_frame_source(config))


def _frame_source(config: dict) -> str:
    return f"frame {config['index']}"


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
        arrays = frame_arrays(frame)
        attrs = {"index": index, "name": name, "config": config, "record": frame.record,
                 "calibration": frame.calibration, "channels": list(frame.channels), "image_units": frame.image_units,
                 "spot_columns": list(frame.spots)}
        checksums = {path: array_digest(array) for path, array in arrays.items()}
        checksums["attributes"] = attributes_digest(attrs)
        write_group(store_path, "frames", name, {**attrs, "checksums": checksums}, arrays, timer)
        shutil.rmtree(store_path / "failed" / name, ignore_errors=True)  # from an earlier run
        return {"index": index, "name": name, "status": "complete", "error": None}
    except Exception as exc:  # the frame fails, the run goes on
        error = f"{type(exc).__name__}: {exc}"
        record_failure(store_path, name, index, error, traceback.format_exc(), config, timer)
        return {"index": index, "name": name, "status": "failed", "error": error}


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
    repaired: dict[str, str] = field(default_factory=dict)  # resumed: damaged frames rendered again -> problem


def run_sweep(sweep: Sweep, store: str | Path, *, workers: int = 1, scheduler: str | None = None,
              threads_per_worker: int | None = None, resume: bool = False, force: bool = False,
              progress: Progress | None = None) -> RunSummary:
    """Render every frame of ``sweep`` into the Zarr store ``store``.

    ``workers``: local worker processes (or LocalCluster workers). ``scheduler``: None for a local
    process pool, ``"local-dask"`` for a dask.distributed LocalCluster, or the address of an
    existing Dask scheduler (whose workers should run one task at a time, ``--nthreads 1``).
    ``threads_per_worker``: render threads of each worker (default: cores / workers locally, the
    renderer's default on a remote cluster). ``progress``: slio.progress callback. ``resume``: render only the frames not complete
    (failed ones again). ``force``: replace an existing store. Never raises for a failing frame;
    a run that stops early (a worker died, Ctrl-C) still consolidates the manifest.
    """
    store = Path(store)
    if workers < 1:
        raise ConfigError(f"--workers: expected an integer >= 1, got {workers}")
    if threads_per_worker is None and scheduler in (None, LOCAL_DASK):
        threads_per_worker = max(1, (os.cpu_count() or 1) // workers)
    started = time.monotonic()
    counts = {"done": 0, "failed": 0}
    todo: list[int] = []

    def on_result(result: dict) -> None:
        counts["done"] += 1
        counts["failed"] += result["status"] == "failed"
        if progress is not None:
            elapsed = time.monotonic() - started
            failed = f", {counts['failed']} failed" if counts["failed"] else ""
            progress(counts["done"] / max(len(todo), 1), f"{counts['done']}/{len(todo)} frames  "
                     f"{counts['done'] / elapsed if elapsed > 0 else 0.0:.2f} frames/s{failed}")

    interrupted = None
    with contextlib.ExitStack() as stack:
        stack.enter_context(lock_store(store))  # one driver at a time: a second one is refused here
        resuming = check_store(store, sweep, resume=resume, force=force)
        # a bad scheduler address fails before the store is changed
        client = None if scheduler is None else stack.enter_context(_dask_client(scheduler, workers))
        todo, repaired = prepare_store(store, sweep, resuming=resuming)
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
                      seconds=time.monotonic() - started, interrupted=interrupted, repaired=repaired)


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
