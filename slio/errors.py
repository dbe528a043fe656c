"""The one base class of the errors a user can fix.

Every problem with what a user gave (a file, a field, a command-line argument, an output path) or
with the machine's setup (no usable LLVM for the renderer) raises an ``InputError`` subclass whose
message names the file and the field, what was expected and what was found. A command-line tool
catches ``InputError`` once, prints its first line and exits with status 2; any other exception is
a bug, shown with its traceback.
"""
from __future__ import annotations

import sys
import traceback
from typing import Callable

__all__ = ["InputError", "OutputExistsError", "run_command"]


class InputError(ValueError):
    """Bad user input or setup: the message names the file and field (``file: field: expected ..., got ...``)."""


class OutputExistsError(InputError, FileExistsError):
    """An output path that exists and may not be replaced (no ``--force``), or is not this project's to replace."""


def run_command(prog: str, command: Callable[[], int | None]) -> int:
    """Run a command-line tool's ``command`` and turn what it raises into an exit status.

    InputError: one line ``<prog>: error: <message>`` on stderr, status 2. Any other exception is a
    bug: its traceback, a line asking for a report, status 70 (EX_SOFTWARE). KeyboardInterrupt
    passes through (the tool decides what an interruption means).
    """
    try:
        return command() or 0
    except InputError as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        raise
    except Exception:  # a bug: show everything, and say so
        traceback.print_exc()
        print(f"{prog}: internal error: this is a bug in {prog}, not a problem with your input. Please report it "
              f"with the traceback above and the command you ran.", file=sys.stderr)
        return 70
