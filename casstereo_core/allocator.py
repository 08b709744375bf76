"""glibc malloc tuning for CPU work on large tensors."""
from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit
_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Serve tensor-sized blocks from the heap and keep what is freed, once per process.

    By default glibc maps every block above its (dynamic) mmap threshold afresh and returns
    it on free, so each large activation pays first-touch page faults; on this project's
    2-core reference machine that made a 640x480 forward pass several times slower. Resident
    memory then stays at its high-water mark instead of shrinking between frames. Returns
    whether the tuning is in effect (False off glibc).
    """
    global _applied
    if _applied is None:
        mallopt = _libc_function("mallopt")
        _applied = bool(mallopt and mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)
                        and mallopt(M_TRIM_THRESHOLD, 1 << 30))
    return _applied


def release_freed_heap() -> bool:
    """Return the heap's freed pages to the system now (glibc's malloc_trim), whatever the trim
    threshold, so that the resident memory counts what is in use; False off glibc."""
    trim = _libc_function("malloc_trim")
    if trim is None:
        return False
    trim(0)
    return True


def _libc_function(name: str) -> Callable[..., int] | None:
    """The C library's function ``name``, or None where there is none (not glibc)."""
    library = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(library), name, None) if library else None
    except OSError:
        return None
