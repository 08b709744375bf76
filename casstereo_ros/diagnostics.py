"""stereo_node's health: rolling timing stats, rates, counters -> diagnostic_msgs/DiagnosticArray.

Thread-safe: the subscription callbacks and the inference worker both report here. Times are
monotonic seconds passed in by the caller, so the logic is testable without a clock.
"""
from __future__ import annotations

import threading
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

STATUS_NAME = "casstereo: stereo_node"
TIMING_WINDOW = 100    # samples behind last / mean / p95
RATE_WINDOW_S = 5.0    # seconds behind each rate
RECENT_S = 3.0         # an event this recent sets the level
INPUT_TIMEOUT_S = 2.0  # no image for this long after the first: inputs stopped (ERROR)

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


class RollingStats:
    """last, mean and 95th percentile of the latest ``window`` samples."""

    def __init__(self, window: int = TIMING_WINDOW) -> None:
        self._values: deque[float] = deque(maxlen=window)

    def add(self, value: float) -> None:
        self._values.append(float(value))

    def __len__(self) -> int:
        return len(self._values)

    @property
    def last(self) -> float:
        return self._values[-1] if self._values else float("nan")

    @property
    def mean(self) -> float:
        return float(np.mean(self._values)) if self._values else float("nan")

    @property
    def p95(self) -> float:
        return float(np.percentile(self._values, 95)) if self._values else float("nan")


class RateMeter:
    """Events per second over the last ``window_s`` seconds (0 with fewer than two events)."""

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def tick(self, now: float) -> None:
        self._times.append(now)
        self._prune(now)

    @property
    def last(self) -> float | None:
        return self._times[-1] if self._times else None

    def rate(self, now: float) -> float:
        self._prune(now)
        if len(self._times) < 2:
            return 0.0
        return (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)

    def _prune(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()


@dataclass(frozen=True)
class Problem:
    """One kind of event that sets the level while recent."""

    level: bytes
    kind: str
    message: str
    time: float


class StereoDiagnostics:
    """Accumulates what stereo_node does and renders it as one DiagnosticStatus.

    Levels: STALE before the first input; ERROR on a recent input error or inference failure,
    or when inputs stopped; WARN on recently dropped pairs (falling behind), frame warnings or
    non-monotonic stamps; else OK.
    """

    def __init__(self, streams: tuple[str, ...], image_streams: tuple[str, ...],
                 error_kinds: tuple[str, ...], warning_kinds: tuple[str, ...]) -> None:
        self._lock = threading.Lock()
        self._streams = streams
        self._image_streams = image_streams
        self._arrivals = {s: RateMeter() for s in streams}
        self._synced = RateMeter()
        self._published = RateMeter()
        self._timings: dict[str, RollingStats] = {}
        self._latency = RollingStats()
        self._errors: Counter[str] = Counter({k: 0 for k in error_kinds})
        self._warnings: Counter[str] = Counter({k: 0 for k in warning_kinds})
        self._counts = Counter(processed=0, dropped=0, failures=0)
        self._problems: dict[str, Problem] = {}
        self._sync_discarded: dict[str, int] = {s: 0 for s in streams}
        self._sync_non_monotonic: dict[str, int] = {s: 0 for s in streams}

    def arrival(self, stream: str, now: float) -> None:
        with self._lock:
            self._arrivals[stream].tick(now)

    def synchronised(self, now: float, dropped: bool) -> None:
        """A matched set was queued for inference; ``dropped``: it replaced one still waiting."""
        with self._lock:
            self._synced.tick(now)
            if dropped:
                self._counts["dropped"] += 1
                self._problems["dropped"] = Problem(WARN, "dropped", "falling behind: inference is "
                                                    "slower than the input, older pairs dropped", now)

    def sync_stats(self, discarded: dict[str, int], non_monotonic: dict[str, int], now: float) -> None:
        """The synchroniser's cumulative counters per stream (SyncStats)."""
        with self._lock:
            grew = [s for s in self._streams if non_monotonic.get(s, 0) > self._sync_non_monotonic[s]]
            self._sync_discarded.update(discarded)
            self._sync_non_monotonic.update(non_monotonic)
            if grew:
                self._problems["non_monotonic_stamp"] = Problem(
                    WARN, "non_monotonic_stamp", f"stamps on {', '.join(grew)} did not increase", now)

    def published(self, now: float, timings_ms: dict[str, float], latency_ms: float) -> None:
        with self._lock:
            self._published.tick(now)
            self._counts["processed"] += 1
            for name, value in timings_ms.items():
                self._timings.setdefault(name, RollingStats()).add(value)
            self._latency.add(latency_ms)

    def input_error(self, kind: str, message: str, now: float) -> None:
        with self._lock:
            self._errors[kind] += 1
            self._problems["error"] = Problem(ERROR, kind, message, now)

    def frame_warning(self, kind: str, message: str, now: float) -> None:
        with self._lock:
            self._warnings[kind] += 1
            self._problems[f"warning {kind}"] = Problem(WARN, kind, message, now)

    def failure(self, message: str, now: float) -> None:
        """Inference or publishing failed for a reason other than the input."""
        with self._lock:
            self._counts["failures"] += 1
            self._problems["failure"] = Problem(ERROR, "failure", message, now)

    def status(self, now: float, info: dict[str, str], hardware_id: str) -> DiagnosticStatus:
        """The status now; ``info`` (device, preset, weights ...) is copied into the values."""
        with self._lock:
            level, message = self._level(now)
            values = dict(info)
            values.update(self._values(now))
        return DiagnosticStatus(level=level, name=STATUS_NAME, message=message, hardware_id=hardware_id,
                                values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def report(self, now: float, stamp: Time, info: dict[str, str], hardware_id: str) -> DiagnosticArray:
        return DiagnosticArray(header=Header(stamp=stamp), status=[self.status(now, info, hardware_id)])

    def _level(self, now: float) -> tuple[bytes, str]:
        images = [self._arrivals[s] for s in self._image_streams]
        last_image = max((m.last for m in images if m.last is not None), default=None)
        if last_image is None:
            return STALE, "waiting for input"
        if now - last_image > INPUT_TIMEOUT_S:
            return ERROR, f"inputs stopped: no image for {now - last_image:.1f} s"
        recent = [p for p in self._problems.values() if now - p.time <= RECENT_S]
        if not recent:
            return OK, "running"
        worst = max(recent, key=lambda p: (p.level, p.time))
        return worst.level, (worst.message if worst.kind == "dropped" else f"{worst.kind}: {worst.message}")

    def _values(self, now: float) -> dict[str, str]:
        values = {f"input rate {s} (Hz)": f"{m.rate(now):.2f}" for s, m in self._arrivals.items()}
        values["synchronised rate (Hz)"] = f"{self._synced.rate(now):.2f}"
        values["output rate (Hz)"] = f"{self._published.rate(now):.2f}"
        for name, stats in [*self._timings.items(), ("latency", self._latency)]:
            for stat in ("last", "mean", "p95"):
                values[f"{name} {stat} (ms)"] = f"{getattr(stats, stat):.1f}"
        values["pairs processed"] = str(self._counts["processed"])
        values["pairs dropped"] = str(self._counts["dropped"])
        values["unsynchronised messages"] = str(sum(self._sync_discarded.values()))
        for stream in self._streams:
            values[f"unsynchronised {stream}"] = str(self._sync_discarded[stream])
        values["non-monotonic stamps"] = str(sum(self._sync_non_monotonic.values()))
        values["input errors"] = str(sum(self._errors.values()))
        for kind, count in self._errors.items():
            values[f"input error {kind}"] = str(count)
        for kind, count in self._warnings.items():
            values[f"warning {kind}"] = str(count)
        values["inference failures"] = str(self._counts["failures"])
        problems = sorted(self._problems.values(), key=lambda p: p.time)
        values["last problem"] = f"{problems[-1].kind}: {problems[-1].message}" if problems else ""
        return values
