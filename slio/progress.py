"""The progress line every long command prints on stderr (render, calibration set, dataset, slbench).

A progress callback is ``progress(fraction, message)``: fraction done in [0, 1] and what is being
done. ``ProgressLine`` shows it as ``[########----------]  40%  message  12.0 s, ETA 18 s``:
rewritten in place on a terminal; elsewhere (a log, CI) a new line at most every ``every_s``
seconds, and always the last one.
"""
from __future__ import annotations

import math
import sys
import time
from typing import Callable, TextIO

__all__ = ["Progress", "ProgressLine", "duration"]

#: progress callback: (fraction done 0..1, message)
Progress = Callable[[float, str], None]


def duration(seconds: float) -> str:
    """``"42 s"``, ``"3 min 05 s"``, ``"1 h 02 min"``; ``"?"`` when not finite."""
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


class ProgressLine:
    """A ``Progress`` callback that draws a bar with the elapsed time and an estimate of what is left."""

    def __init__(self, stream: TextIO | None = None, *, every_s: float = 5.0, width: int = 20):
        self.stream = stream if stream is not None else sys.stderr
        self.every_s, self.width = every_s, width
        self.start, self.last_s = time.monotonic(), -math.inf
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def __call__(self, fraction: float, message: str) -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        elapsed = time.monotonic() - self.start
        eta = elapsed * (1.0 - fraction) / fraction if fraction > 0 else math.nan
        filled = int(round(self.width * fraction))
        text = (f"[{'#' * filled}{'-' * (self.width - filled)}] {100 * fraction:3.0f}%  {message}  "
                f"{elapsed:.1f} s" + ("" if fraction >= 1 else f", ETA {duration(eta)}"))
        if self.tty:
            self.stream.write(f"\r{text:<100.100}" + ("\n" if fraction >= 1 else ""))
        elif fraction >= 1 or elapsed - self.last_s >= self.every_s:
            self.stream.write(text + "\n")
            self.last_s = elapsed
        self.stream.flush()
