"""SIGINT and SIGTERM as a stop request that loops check between units of work.

Python's default SIGINT handler raises KeyboardInterrupt wherever the main thread is: between
writing one output topic of a frame and the next, between an optimiser step and the step count,
inside an rclpy call. A flag checked at the loop's top makes each unit of work (a replayed
message, a training step) all-or-nothing. The handler is installed even where the shell started
the process with SIGINT ignored (a background job), so `kill -INT` still stops it cleanly.
"""
from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_requests() -> Iterator[threading.Event]:
    """An event that SIGINT/SIGTERM set while the block runs; the previous handlers come back after.

    Off the main thread (where Python cannot install handlers) the event is never set by a signal."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.signal(s, lambda _signum, _frame: stop.set()) for s in STOP_SIGNALS}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            if handler is not None:
                signal.signal(s, handler)


@contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM off for the block (writing a set of result files that belong together),
    then raise KeyboardInterrupt if one came."""
    with stop_requests() as stop:
        yield
    if stop.is_set():
        raise KeyboardInterrupt
