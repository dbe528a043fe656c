"""Process memory setting for long decoding runs (many frames decoded in one process).

glibc's malloc gives freed blocks above its mmap threshold (128 KiB at start, adapting up to
32 MiB) back to the kernel, so a decoder that allocates the same frame-sized arrays for every frame
page-faults them in again each time, and numpy asks for transparent huge pages for arrays of
>= 4 MiB. How much a fault costs depends on the machine: on this project's 2-core CI-class VM a
2 MiB huge-page fault took ~30 ms after a large free (measured: the ncut k-means of one bowel frame,
~12 huge-page faults, 430 ms against 85 ms with its memory already mapped; a whole ncut decode,
interleaved runs, 0.90 s against 1.2-1.3 s on the heart phantom, 1.03-1.07 against 1.14-1.17 s on
the bowel; the fast decode, whose arrays glibc keeps by itself, is unchanged).

``retain_freed_memory`` keeps freed memory in the process for reuse: a stream of frames then
runs without page faults after the first (the steady state a video decoder is in). It is
process-wide, so it is called by the programs that decode many frames (``slbench``, the decode
benchmarks), never on import. The price is a higher peak: freed blocks are reused where they fit,
so the heap fragments (benchmarks/decode_tissue.py: peak 386 MB with glibc's default, 474 MB retained).
"""
from __future__ import annotations

import ctypes

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX)


def retain_freed_memory() -> bool:
    """Keep freed heap memory in the process: no trimming, and blocks up to 32 MiB (a 1024 x 768 x 8
    float32 frame is 24 MiB) from the heap instead of fresh kernel mappings (glibc ``mallopt``).
    Returns True when set, False where the C library has no (working) mallopt (nothing changed)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter is linked with
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)) and bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX))
