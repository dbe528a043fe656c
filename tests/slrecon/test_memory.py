"""slrecon.memory: freed memory kept in the process, so a stream of frames does not page-fault."""
from __future__ import annotations

import platform
import subprocess
import sys

import pytest

_WORK = """
import resource, sys
import numpy as np
if sys.argv[1] == "retain":
    from slrecon.memory import retain_freed_memory
    assert retain_freed_memory()
def frame():  # the allocation pattern of a decode: a frame, its channel sum, temporaries of other sizes
    a = np.ones((768, 1024, 8), np.float32); s = a.sum(axis=2); t = np.ones(3 << 20); d = s * 2.0
    del a, t
    return d, np.zeros((400, 400, 8))
frame()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(4):
    frame()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _page_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _WORK, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt settings are glibc's")
def test_retained_memory_is_reused_without_page_faults():
    # Default glibc: the 24 MiB frame and 24 MiB temporary are fresh mappings each time (measured
    # ~10700 minor faults over the 4 frames here; >= ~100 even if all were 2 MiB huge pages);
    # retained, the second frame on reuses the heap: 0 measured, < 100 allowed for the
    # interpreter's own small allocations. Compared as a ratio, not against a fixed count, so that a
    # host whose huge pages back the frames (~100 faults by default) still shows the difference.
    retained, default = _page_faults("retain"), _page_faults("default")
    assert retained < 100
    assert default > 10 * max(retained, 1)
