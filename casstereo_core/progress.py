"""One progress bar style for every long job (training, evaluation, replay)."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")

TTY_REFRESH_S = 0.1
LOG_REFRESH_S = 10.0


def progress(iterable: Iterable[T] | None = None, total: int | None = None,
             desc: str | None = None, unit: str = "it", disable: bool = False,
             leave: bool = True, initial: int = 0) -> tqdm:
    """A tqdm bar on stderr showing count, rate and ETA.

    Wrap an iterable, or pass only `total` and call `.update(n)`.  When stderr
    is not a terminal (logs, CI) the bar refreshes every 10 s instead of
    continuously so log files stay short; `disable=True` turns it off. `initial`: work
    already done (a resumed job), counted in the position but not in the rate.
    """
    interactive = sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, leave=leave, initial=initial,
                file=sys.stderr, dynamic_ncols=interactive,
                mininterval=TTY_REFRESH_S if interactive else LOG_REFRESH_S)
