"""Pairing of several message streams by header stamp (ExactTime or ApproximateTime).

Pure Python, no ROS: callers pass stamps in integer nanoseconds. The first stream is the
pivot of approximate matching (the left image). Each stream keeps at most ``queue_size``
messages; messages that leave a queue without being matched are counted as discarded.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence


@dataclass
class SyncStats:
    """Counters per stream name: matched sets, discarded (never matched) messages, and
    stamps that did not increase (a time jump back resets all queues; a repeat is dropped)."""

    matched: int = 0
    discarded: dict[str, int] = field(default_factory=dict)
    non_monotonic: dict[str, int] = field(default_factory=dict)


class TimeSynchronizer:
    """Emits one message per stream whose stamps are equal (exact) or nearest (approximate).

    approximate: match each pivot message with the nearest message of every other stream, once
    no nearer one can still arrive (that stream has reached the pivot's stamp);
    tolerance_ns > 0 bounds |stamp - pivot stamp|, 0 leaves it unbounded.
    When several sets are ready the newest wins and older messages are discarded.
    """

    def __init__(self, streams: Sequence[str], queue_size: int = 5, approximate: bool = False,
                 tolerance_ns: int = 0, stats: SyncStats | None = None) -> None:
        """``stats``: counters to continue (those of a synchroniser this one replaces)."""
        if len(streams) < 2 or len(set(streams)) != len(streams):
            raise ValueError(f"need two or more distinct stream names, got {list(streams)}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size}")
        if tolerance_ns < 0:
            raise ValueError(f"tolerance must be non-negative, got {tolerance_ns} ns")
        self.streams = tuple(streams)
        self.queue_size = queue_size
        self.approximate = approximate
        self.tolerance_ns = tolerance_ns
        self._queues: dict[str, deque[tuple[int, Any]]] = {s: deque() for s in self.streams}
        self._last_stamp: dict[str, int] = {}
        self.stats = stats or SyncStats(discarded={s: 0 for s in self.streams},
                                        non_monotonic={s: 0 for s in self.streams})

    def add(self, stream: str, stamp_ns: int, msg: Any) -> tuple[Any, ...] | None:
        """Queue ``msg``; return a matched set (one message per stream, in ``streams`` order)
        if this message completed one, else None."""
        if stream not in self._queues:
            raise KeyError(f"unknown stream {stream!r}; streams are {', '.join(self.streams)}")
        last = self._last_stamp.get(stream)
        if last is not None and stamp_ns <= last:
            self.stats.non_monotonic[stream] += 1
            if stamp_ns == last:
                return None
            self.reset()
        self._last_stamp[stream] = stamp_ns
        queue = self._queues[stream]
        queue.append((stamp_ns, msg))
        if len(queue) > self.queue_size:
            queue.popleft()
            self.stats.discarded[stream] += 1
        chosen = self._match_approximate() if self.approximate else self._match_exact(stamp_ns)
        if chosen is None:
            return None
        self.stats.matched += 1
        return tuple(self._take(s, chosen[s]) for s in self.streams)

    def reset(self) -> None:
        """Forget all queued messages and last stamps (counting the queued ones as discarded)."""
        for stream, queue in self._queues.items():
            self.stats.discarded[stream] += len(queue)
            queue.clear()
        self._last_stamp.clear()

    def _match_exact(self, stamp_ns: int) -> dict[str, int] | None:
        if all(any(t == stamp_ns for t, _ in q) for q in self._queues.values()):
            return {s: stamp_ns for s in self.streams}
        return None

    def _match_approximate(self) -> dict[str, int] | None:
        pivot_stream, *others = self.streams
        for pivot, _ in reversed(self._queues[pivot_stream]):
            chosen = {pivot_stream: pivot}
            for stream in others:
                stamp = self._nearest(stream, pivot)
                if stamp is None:
                    break
                chosen[stream] = stamp
            else:
                return chosen
        return None

    def _nearest(self, stream: str, pivot: int) -> int | None:
        """The stamp in ``stream`` nearest to ``pivot`` if it is final and within tolerance."""
        queue = self._queues[stream]
        if not queue or (queue[-1][0] < pivot):
            return None
        stamp = min((t for t, _ in queue), key=lambda t: (abs(t - pivot), t))
        if self.tolerance_ns and abs(stamp - pivot) > self.tolerance_ns:
            return None
        return stamp

    def _take(self, stream: str, stamp_ns: int) -> Any:
        """Remove and return the message at ``stamp_ns``; older ones are discarded."""
        queue = self._queues[stream]
        while queue[0][0] < stamp_ns:
            queue.popleft()
            self.stats.discarded[stream] += 1
        return queue.popleft()[1]
