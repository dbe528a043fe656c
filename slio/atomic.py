"""Outputs written atomically: a reader never sees a half-written file or directory, a failed write
leaves what was there before intact, and ``--force`` replaces only what this project wrote.

A directory is written into a temporary sibling ``.NAME.partial-HOST-PID-XXXX`` and renamed into
place when complete; one that a killed process left behind is removed by the next write of the
same output on the same host (its PID no longer runs). Errors of the file system (no space, no
permission) become an ``OutputError`` naming the path, and nothing half-written stays.
"""
from __future__ import annotations

import os
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Callable

from slio.errors import InputError, OutputExistsError

__all__ = ["OutputError", "write_file_atomic", "write_dir_atomic", "check_output", "remove_stale_partials"]


class OutputError(InputError):
    """An output that cannot be written (a directory that is not writable, a full disk); names the path."""


def _host() -> str:
    return socket.gethostname().replace(".", "_").replace("-", "_") or "host"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove the temporary siblings (``.NAME.partial-HOST-PID-*``, ``.NAME.old-HOST-PID``) that processes of
    this host which no longer run left next to ``out``; returns what was removed."""
    removed = []
    host = _host()
    for kind in ("partial", "old"):
        for path in out.parent.glob(f".{out.name}.{kind}-{host}-*"):
            pid_text = path.name[len(f".{out.name}.{kind}-{host}-"):].split("-")[0]
            if pid_text.isdigit() and not _alive(int(pid_text)):
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def check_output(out: str | Path, *, force: bool, owned: Callable[[Path], bool] | None = None,
                 what: str = "output") -> Path:
    """Check before any work that ``out`` can be written: it does not exist, or ``force`` is given and
    ``owned(out)`` says this project wrote it (a frame, a decode, a results file: never another file or
    directory); and its directory is writable. Raises OutputExistsError / OutputError naming it."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not force:
            raise OutputExistsError(f"{out}: already exists (use --force to replace it)")
        if owned is not None and not owned(out):
            raise OutputExistsError(f"{out}: exists and is not a {what} this project wrote: --force replaces only "
                                    f"those (remove it yourself, or choose another --out)")
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = tempfile.mkdtemp(prefix=f".{out.name}.check-", dir=parent)
        os.rmdir(probe)
    except OSError as exc:
        raise OutputError(f"{out}: cannot write in {parent} ({_reason(exc, parent)})") from None
    return out


def _reason(exc: OSError, directory: Path) -> str:
    """Why ``directory`` cannot be written in: a file on its path (mkdir says only "File exists"), or the OS's words."""
    blocker = next((p for p in (directory, *directory.parents) if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        return f"{blocker} is a file, not a directory"
    return exc.strerror or str(exc)


def write_file_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically (temporary file in the same directory, then os.replace), so a
    reader never sees it half-written and a failed write leaves the old file intact."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OutputError(f"{path}: cannot write ({exc.strerror or exc})") from None
        raise
    return path


def write_dir_atomic(out_dir: str | Path, writer: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Create ``out_dir`` atomically: ``writer(tmp)`` fills a temporary sibling directory, which is
    renamed into place only when complete, so a failure never leaves a partial directory (and an
    existing ``out_dir``, replaced only when ``overwrite``, survives a failed write intact)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise OutputExistsError(f"{out_dir}: already exists (use overwrite / --force to replace it)")
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f"{out_dir}: is a file, not a directory this project wrote: not replaced")
    tag = f"{_host()}-{os.getpid()}"
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(out_dir)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-{tag}-", dir=out_dir.parent))
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot write in {out_dir.parent} ({exc.strerror or exc})") from None
    try:
        writer(tmp)
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{tag}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise OutputError(f"{out_dir}: cannot write ({exc.strerror or exc}); nothing was written") from None
        raise
    return out_dir
