"""This process's resident memory (RSS): now, at its peak, and a peak restarted at a chosen moment.

A peak measured from process start hides what runs after a larger transient: an ONNX export
before the first frame, say, whose peak the frames' own may never pass. On Linux the kernel's
high-water mark restarts when "5" is written to ``/proc/self/clear_refs`` (Linux 4.0 and
later); elsewhere the peak is the process's since it started. Heap pages that were freed but
not returned to the system stay resident (``allocator.keep_freed_memory`` keeps them on
purpose) and are reused by later allocations without a rise, so ``baseline_mb`` returns them
first (``allocator.release_freed_heap``).
"""
from __future__ import annotations

import resource
from pathlib import Path

from .allocator import release_freed_heap

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _status_mb(key: str) -> float | None:
    """A ``kB`` line of /proc/self/status in MB; None where there is no such file."""
    try:
        lines = _STATUS.read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        if line.startswith(f"{key}:"):
            return int(line.split()[1]) / 1024.0
    return None


def resident_mb() -> float:
    """RSS now (MB); the peak where the system does not say (no /proc)."""
    now = _status_mb("VmRSS")
    return peak_resident_mb() if now is None else now


def peak_resident_mb() -> float:
    """Peak RSS (MB) since the process started or since ``restart_peak``."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def restart_peak() -> bool:
    """Restart the peak at the RSS of now; False where the system cannot (the peak then stays
    the process's since it started)."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def baseline_mb() -> float:
    """Start measuring a rise: free heap pages go back to the system and the peak restarts.
    Returns the RSS (MB) to measure ``peak_resident_mb()`` against later: the RSS in use now,
    or the peak so far where the peak cannot restart."""
    release_freed_heap()
    return resident_mb() if restart_peak() else peak_resident_mb()
