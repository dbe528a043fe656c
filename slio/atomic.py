"""Outputs written atomically: a reader never sees a half-written file or directory, and a failed
write leaves what was there before intact."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

from slio.errors import OutputExistsError

__all__ = ["write_file_atomic", "write_dir_atomic"]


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
        raise OutputExistsError(f"{out_dir}: already exists (use overwrite / --force to replace it)")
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
