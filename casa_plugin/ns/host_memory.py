"""Keep freed tensor memory in the process heap (glibc), so training steps stop page-faulting.

A CPU training step allocates and frees hundreds of temporaries of 1-30 MB (16k samples x 128
features is 8 MB). glibc serves each allocation above its mmap threshold with a fresh
``mmap`` and returns it to the kernel when freed, and trims the heap top beyond its trim
threshold, so every step first-touches (page-faults and zeroes) its temporaries again (its cost on a
``cpu``-recipe step: docs/performance.md). Raising the mmap
threshold to glibc's maximum (32 MB on 64-bit) and the trim threshold above any step's
working set makes the heap keep and reuse those pages. The price: the process's resident
memory stays at its peak instead of shrinking between steps (the peak recurs every step).

Nothing changes numerically. Linux with glibc only. It changes the whole process's allocator, so it is applied
where casa owns the process: ``casa train`` and ``casa demo`` (and the trainings ``casa ablate`` starts) apply it
unless ``CASA_MALLOC_TUNING=0``; nerfstudio's own commands (``ns-train``, ``ns-viewer``, ``ns-render``) load the
model with the allocator as it is unless ``CASA_MALLOC_TUNING=1`` opts in.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

#: mallopt parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX = 4 MiB x sizeof(long))
MMAP_THRESHOLD_MAX = 32 * 2**20
#: heap top kept instead of trimmed: above a CPU training step's working set
TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: its largest value, 2 GiB

_applied = False


def keep_freed_memory(by_default: bool) -> bool:
    """Apply the settings above once per process; True when they are in effect. ``by_default``: whether to apply
    them when ``CASA_MALLOC_TUNING`` is not set (casa's own commands: True; a model loaded by nerfstudio's commands:
    False); ``CASA_MALLOC_TUNING=0`` never applies them, ``=1`` always."""
    global _applied
    if _applied:
        return True
    setting = os.environ.get("CASA_MALLOC_TUNING")
    wanted = by_default if setting is None else setting != "0"
    if not sys.platform.startswith("linux") or not wanted:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl): leave the allocator alone
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied
