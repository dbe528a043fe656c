"""Computed tables kept on disk, so that each is computed once per machine, not once per process.

The diffusion profiles' Monte Carlo (slsim.diffusion) and the tissues' adding-doubling reflectances
(slsim.tissue) are deterministic functions of their parameters: their results are saved under
``cache_dir()`` in files named by those parameters (and by what computed them), and read back
exactly (.npy). A missing, unreadable or read-only cache only costs the recomputation.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["cache_dir", "cached_array"]


def cache_dir() -> Path:
    """$SLSIM_CACHE_DIR, else $XDG_CACHE_HOME/slsim, else ~/.cache/slsim."""
    if "SLSIM_CACHE_DIR" in os.environ:
        return Path(os.environ["SLSIM_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "slsim"


def cached_array(relative_path: str, compute: Callable[[], np.ndarray], *, shape: tuple[int, ...]) -> np.ndarray:
    """The array kept at ``cache_dir() / relative_path``, else ``compute()`` saved there (atomically:
    a temporary file renamed into place, so parallel workers that race write the same bytes).
    ``shape``: what a kept array must have (anything else is recomputed)."""
    path = cache_dir() / relative_path
    try:
        kept = np.load(path, allow_pickle=False)
        if kept.shape == shape:
            return kept
    except (OSError, ValueError, EOFError):
        pass
    value = np.asarray(compute())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npy", delete=False) as tmp:
            np.save(tmp, value)
        os.replace(tmp.name, path)
    except OSError:
        pass
    return value
