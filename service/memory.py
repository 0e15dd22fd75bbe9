"""Allocator settings for a long-running inference process (glibc's malloc on Linux).

Why: a step allocates and frees tens of MB of activations per frame. By default glibc serves blocks above a
dynamic threshold (128 KiB at first) with fresh ``mmap`` pages and gives freed memory back to the kernel; a
thread's own arena -- the inference worker is a thread -- is made of heaps of at most 64 MiB that are unmapped
when they empty. The next frame then faults every page in again and the kernel zeroes it. Measured with the
bundled model (bf16-mixed, 768x576, steps on a thread other than the one that loaded the model, as in the
service): 800-11,700 minor page faults per frame and 73-101 ms per step; with the settings below, 0-1,700 faults
and 73-79 ms (the spread is this shared host's).

Training allocates larger blocks than 32 MiB, glibc's largest mmap threshold: one batch-16 activation at 384x384
is [16, 32, 192, 192] fp32, 75 MiB. Those are still mapped and unmapped per operation, so ``gsdt train`` also turns
``mmap`` off (``large_blocks=True``). Measured (light model, batch 16, 384x384, fp32, 8 steps, 2 cores, same losses):
with the inference settings alone 31.9 M minor page faults, 95 s of system time beside 100 s of user time, 108 s;
with mmap off 4.3 M faults, 23 s system, 61 s (1.8x faster), peak resident 14.2 GB instead of 10.9 GB.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)

# mallopt parameter numbers (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8

# glibc's own environment variables for the same settings: a user who sets them keeps them.
_ENV = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_ARENA_MAX", "MALLOC_MMAP_MAX_")

MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD_BYTES = 512 * 1024 * 1024
LARGE_TRIM_THRESHOLD_BYTES = 2**31 - 1  # mallopt takes an int


def keep_freed_memory(*, large_blocks: bool = False) -> bool:
    """One malloc arena for every thread (the main one, which grows without the 64 MiB heap limit), blocks up to
    32 MiB served from it, and up to 512 MiB of freed memory kept for reuse.

    The resident size then stays near its high-water mark instead of following each frame down and up; a
    shared arena costs a lock that a handful of threads (event loop, decoders, one worker) hardly contend for.

    ``large_blocks``: serve blocks of any size from the heap (no ``mmap`` at all) and keep up to 2 GiB of freed
    memory, for training's batch activations above 32 MiB.

    Returns whether the settings were applied (False off glibc, or when one of glibc's own variables, ``_ENV``,
    is set).
    """
    if not sys.platform.startswith("linux") or any(name in os.environ for name in _ENV):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    trim = LARGE_TRIM_THRESHOLD_BYTES if large_blocks else TRIM_THRESHOLD_BYTES
    settings = [(_M_ARENA_MAX, 1), (_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES), (_M_TRIM_THRESHOLD, trim)]
    if large_blocks:
        settings.append((_M_MMAP_MAX, 0))
    ok = all(mallopt(param, value) for param, value in settings)
    if not ok:
        log.warning("mallopt refused the allocator thresholds; per-frame page faults stay as they are")
    return ok
