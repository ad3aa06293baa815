"""Process memory: keep freed memory in the process instead of handing it back to the system at every step.

A training step allocates and frees the same large buffers again and again (a 56 x 56 x 40 chunk of 64
back-projected channels is 32 MB, each convolution's output and gradient a few MB). glibc's ``malloc``
serves blocks above its mmap threshold (at most 32 MB) with fresh ``mmap`` pages and unmaps them when freed,
and it trims the top of its heap back to the system; the next step then touches new pages, one page fault
per 4 KB. On this project's 2-core virtual machine that was about 570,000 page faults in ten 3D-SIS steps.
:func:`keep_freed_memory` tells ``malloc`` to serve every block from its heap and never trim it, so that
the steps reuse the pages they already hold (``docs/main-job.md``). The process keeps its peak memory until
it ends, which is why only the command-line entry point (one command per process) calls it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["keep_freed_memory"]

# mallopt parameters of glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_NEVER_TRIM = 2**31 - 1  # the largest value mallopt takes (an int), 2 GB of free heap top kept


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` keep freed memory for reuse in this process: no ``mmap`` blocks
    (``M_MMAP_MAX`` 0) and no heap trimming below 2 GB of free top (``M_TRIM_THRESHOLD``). Returns whether
    both settings took effect; False where the C library is not glibc (macOS, musl), which is left as it is."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM))
