"""casstereo_core.memory: a rise is measured above the memory in use: the peak restarts and freed heap pages go back."""
import numpy as np
import pytest

from casstereo_core.allocator import release_freed_heap
from casstereo_core.memory import baseline_mb, peak_resident_mb, resident_mb, restart_peak

MB = 2 ** 20


def touched(mb: int) -> np.ndarray:
    """mb megabytes, every page written (resident)."""
    return np.ones(mb * MB // 8)


def test_a_restarted_peak_forgets_an_earlier_transient_and_sees_the_next_allocation():
    transient = touched(400)
    del transient
    before = peak_resident_mb()
    if not restart_peak():
        pytest.skip("this system cannot restart the peak RSS")
    now = resident_mb()
    assert peak_resident_mb() < before - 300  # the 400 MB transient is forgotten
    held = touched(150)
    assert peak_resident_mb() - now > 140
    assert resident_mb() - now > 140
    del held


def test_freed_heap_pages_go_back_to_the_system():
    chunks = [bytearray(64 * 1024) for _ in range(2000)]  # 125 MB in small heap blocks, not mmaps
    del chunks[:-1]  # all but the last, so the heap's top stays in use and cannot shrink by itself
    before = resident_mb()
    if not release_freed_heap():
        pytest.skip("this C library has no malloc_trim")
    assert resident_mb() < before - 80


def test_a_rise_is_measured_above_the_memory_in_use_not_above_what_loading_left():
    if not (release_freed_heap() and restart_peak()):
        pytest.skip("this system cannot release the freed heap or restart the peak")
    loading = [bytearray(64 * 1024) for _ in range(2000)]  # a load that leaves 125 MB freed in the heap
    del loading[:-1]
    base = baseline_mb()
    frames = [bytearray(64 * 1024) for _ in range(1600)]  # the frames' 100 MB, in the same heap
    rise = peak_resident_mb() - base
    del frames
    assert rise > 90  # reusing the freed pages would have shown no rise
