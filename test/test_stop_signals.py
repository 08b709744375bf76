"""SIGINT/SIGTERM become a stop request inside `stop_requests` and act normally again after it."""
import os
import signal
import threading

import pytest

from casstereo_core.stop_signals import stop_requests


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_sets_the_event_instead_of_raising(sig):
    before = signal.getsignal(sig)
    with stop_requests() as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), sig)
        assert stop.wait(5.0)
    assert signal.getsignal(sig) is before


def test_sigint_raises_again_after_the_block():
    with stop_requests():
        pass
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        threading.Event().wait(5.0)


def test_off_the_main_thread_it_installs_nothing():
    seen: list[bool] = []
    before = signal.getsignal(signal.SIGINT)

    def body() -> None:
        with stop_requests() as stop:
            seen.append(stop.is_set())

    worker = threading.Thread(target=body)
    worker.start()
    worker.join()
    assert seen == [False] and signal.getsignal(signal.SIGINT) is before
