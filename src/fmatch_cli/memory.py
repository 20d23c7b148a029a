"""The process's memory allocator, set for fmatch's pattern of allocation: many dense blocks of
a few to 16 MB (the searches' distance blocks, maps.py), each freed soon after.

glibc maps each block above its threshold with fresh pages and unmaps it when freed, so that
every block pays page faults again: in a batch of 5k pairs about a tenth of the time went to
the kernel. Blocks up to 32 MB (glibc's largest threshold) are served from the heap instead,
and up to 256 MB of freed heap is kept for reuse, not returned to the system at once.
"""
from __future__ import annotations

import ctypes
import functools

MMAP_THRESHOLD = 32 << 20  # glibc's maximum on 64-bit systems
TRIM_THRESHOLD = 256 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)


@functools.cache
def reuse_freed_blocks() -> bool:
    """Set glibc's thresholds once per process (module docstring); False where the C library
    is not glibc (nothing changed)."""
    try:
        libc = ctypes.CDLL("libc.so.6")  # glibc's name; absent elsewhere (OSError)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
            bool(libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    except (OSError, AttributeError, TypeError):
        return False
