"""Fixed-rate pacing against the monotonic clock, with period statistics."""

from __future__ import annotations

import time
from collections import deque

import numpy as np


class Pacer:
    """Wait for successive deadlines ``1 / rate_hz`` apart.

    Sleeps until shortly before each deadline and spins for the rest, which keeps the period error
    well under a millisecond on a loaded machine. A tick that overruns is not made up with a burst:
    the schedule restarts from now. ``periods`` keeps the last ``window`` measured periods (s).
    """

    SPIN_S = 0.0008

    def __init__(self, rate_hz: float, window: int = 2000):
        if not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"rate must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.periods: deque[float] = deque(maxlen=window)
        self.overruns = 0
        self._next: float | None = None
        self._last: float | None = None

    def wait(self) -> float:
        """Block until the next deadline; returns the time (monotonic s) it was reached."""
        now = time.perf_counter()
        if self._next is None:
            self._next = now
        else:
            self._next += self.period
            if now > self._next + self.period:
                self.overruns += 1
                self._next = now
        remaining = self._next - time.perf_counter()
        if remaining > self.SPIN_S:
            time.sleep(remaining - self.SPIN_S)
        while time.perf_counter() < self._next:
            pass
        now = time.perf_counter()
        if self._last is not None:
            self.periods.append(now - self._last)
        self._last = now
        return now

    def stats(self) -> dict[str, float]:
        """Mean period and period error percentiles (ms) over the window."""
        if not self.periods:
            return {"ticks": 0, "mean_period_ms": 0.0, "p50_error_ms": 0.0, "p99_error_ms": 0.0, "max_error_ms": 0.0}
        arr = np.fromiter(self.periods, float)
        err = np.sort(np.abs(arr - self.period) * 1e3)
        return {
            "ticks": float(arr.size),
            "mean_period_ms": float(arr.mean() * 1e3),
            "p50_error_ms": _percentile(err, 50.0),
            "p99_error_ms": _percentile(err, 99.0),
            "max_error_ms": float(err[-1]),
            "overruns": float(self.overruns),
        }


def _percentile(ordered: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` (its default, linear interpolation) of values already sorted.

    The loop's thread computes its statistics: ``np.percentile`` partitions through ``np.unique``, whose
    first call imports ``numpy.ma`` (10-13 ms holding the interpreter lock, seen as a late tick)."""
    pos = q / 100.0 * (ordered.size - 1)
    lo = int(pos)
    hi = min(lo + 1, ordered.size - 1)
    return float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo))
