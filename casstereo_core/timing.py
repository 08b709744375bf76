"""Wall-clock timing of named sections (synchronising CUDA so the numbers are real)."""
from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager

import torch

Timer = Callable[[str], AbstractContextManager]


class SectionTimer:
    """Records milliseconds per named section: ``with timer("stage1"): ...``."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.cuda = torch.device(device).type == "cuda"
        self.ms: dict[str, float] = {}

    def _sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self._sync()
        start = time.perf_counter()
        yield
        self._sync()
        self.ms[name] = self.ms.get(name, 0.0) + 1000.0 * (time.perf_counter() - start)


@contextlib.contextmanager
def untimed(name: str) -> Iterator[None]:
    """A timer that records nothing, for training and export."""
    yield
