"""Labelled datasets at scale: a sweep (slsim.sweep) rendered into a Zarr v3 store, by local
processes or a Dask cluster, verified, and read back.

``store``   the store's format (layout, names, checksums, manifest) and atomic frame writes
``run``     ``run_sweep``: one task per frame on a process pool or a Dask cluster; ``render_frame``
``verify``  ``verify``: every array and attribute against its checksums
``read``    ``open_dataset`` -> ``Dataset``: indexing, iteration, batches of numpy arrays

A frame is a pure function of (sweep, index), so any order and any number of workers give the
same store; ``render_frame(sweep, i)`` renders frame i alone, equal to the stored one.
"""
from slsim.dataset.read import Dataset, open_dataset
from slsim.dataset.run import LOCAL_DASK, RunSummary, render_config, render_frame, render_task, run_sweep
from slsim.dataset.store import (DATASET_FORMAT, DATASET_VERSION, DatasetError, StoreError, array_digest, consolidate,
                                 frame_name, record_failure)
from slsim.dataset.verify import VerifyReport, verify

__all__ = ["Dataset", "open_dataset", "LOCAL_DASK", "RunSummary", "render_config", "render_frame", "render_task",
           "run_sweep", "DATASET_FORMAT", "DATASET_VERSION", "DatasetError", "StoreError", "array_digest", "consolidate",
           "frame_name", "record_failure", "VerifyReport", "verify"]
