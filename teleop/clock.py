"""Fixed-rate loops: sleep to an absolute deadline minus a margin, then spin; timing statistics.

``RateLoop.wait()`` returns at the next deadline ``t0 + k T`` (CLOCK_MONOTONIC):
it sleeps until ``SPIN_MARGIN_NS`` before it (the OS wakes a sleeping thread
tens of microseconds late) and spins the rest.  Deadlines are absolute, so
lateness never accumulates; a tick more than ``MAX_CATCH_UP`` periods late
re-bases the schedule instead of firing a burst.  ``shift_ns`` moves the
grid's phase (bounded per tick by the caller; used by the slave's phase lock).

:class:`Histogram` keeps 1-us bins so that percentiles of millions of ticks
cost nothing per tick and little to query.
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np

__all__ = ["SPIN_MARGIN_NS", "RateLoop", "Histogram", "StopFlag", "realtime_setup"]

#: Sleep until this long before the deadline, then spin (ns).  With the timer slack of
#: ``realtime_setup`` a sleep wakes within ~10 us on an idle core, so 60 us suffices; a 200 us margin
#: costs 20 % of a core per 1 kHz loop, which a 2-core machine running four nodes cannot spare.
SPIN_MARGIN_NS = 60_000
#: A tick this many periods late re-bases the schedule.
MAX_CATCH_UP = 5


#: GIL switch interval for the node processes (s): a zenoh callback waits at most this long for the loop thread.
SWITCH_INTERVAL_S = 1e-4
#: Timer slack of the node processes (ns); Linux's default 50 us makes every sleep wake up to 50 us late.
TIMER_SLACK_NS = 1000
_PR_SET_TIMERSLACK = 29


def realtime_setup() -> dict:
    """Best effort, unprivileged: small timer slack (Linux prctl) and a short GIL switch interval.

    Returns what was applied.  Nothing here needs root; real-time scheduling is not attempted.
    """
    import sys
    applied = {"switch_interval_s": SWITCH_INTERVAL_S, "timer_slack_ns": None}
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0) == 0:
                applied["timer_slack_ns"] = TIMER_SLACK_NS
        except (OSError, AttributeError):
            pass
    return applied


class Histogram:
    """Histogram of non-negative durations in 1-us bins up to ``max_us`` (overflow in the last bin), plus max."""

    def __init__(self, max_us: int = 10_000):
        self.counts = np.zeros(max_us + 1, dtype=np.int64)
        self._last = max_us
        self.n = 0
        self.max_ns = 0

    def add_ns(self, v_ns: int) -> None:
        i = v_ns // 1000
        self.counts[i if i < self._last else self._last] += 1
        self.n += 1
        if v_ns > self.max_ns:
            self.max_ns = v_ns

    def percentile_us(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile (us); 0 when empty."""
        if self.n == 0:
            return 0.0
        c = np.cumsum(self.counts)
        i = int(np.searchsorted(c, p / 100.0 * self.n, side="left"))
        return float(min(i + 1, self._last + 1))

    def fraction_above_us(self, limit_us: float) -> float:
        if self.n == 0:
            return 0.0
        return float(self.counts[int(limit_us):].sum()) / self.n

    def summary(self) -> dict:
        return {"n": self.n, "p50": self.percentile_us(50), "p99": self.percentile_us(99),
                "max": self.max_ns / 1000.0}


class RateLoop:
    """Absolute-deadline loop at ``period_ns``; records |period error| and compute time histograms."""

    def __init__(self, period_ns: int, spin_margin_ns: int = SPIN_MARGIN_NS):
        self.period_ns = int(period_ns)
        self.spin_margin_ns = int(spin_margin_ns)
        self.deadline = time.monotonic_ns() + self.period_ns
        self.last_tick_ns = 0
        self.ticks = 0
        self.rebases = 0
        self.period_error = Histogram()
        self.compute = Histogram()
        self.first_tick_ns = 0
        self.late_ns = 0

    def wait(self) -> int:
        """Block until the next deadline; return the tick's start time (ns)."""
        d = self.deadline
        now = time.monotonic_ns()
        rest = d - now - self.spin_margin_ns
        if rest > 0:
            time.sleep(rest * 1e-9)
        while True:
            now = time.monotonic_ns()
            if now >= d:
                break
            time.sleep(0)  # releases the GIL: zenoh's callbacks run during the spin
        self.late_ns = now - d
        if now - d > MAX_CATCH_UP * self.period_ns:
            self.rebases += 1
            self.deadline = now + self.period_ns
        else:
            self.deadline = d + self.period_ns
        if self.ticks:
            self.period_error.add_ns(abs(now - self.last_tick_ns - self.period_ns))
        else:
            self.first_tick_ns = now
        self.last_tick_ns = now
        self.ticks += 1
        return now

    def shift_ns(self, delta_ns: int) -> None:
        """Move the next deadlines by ``delta_ns`` (phase adjustment)."""
        self.deadline += int(delta_ns)

    def done(self) -> None:
        """Mark the end of the tick's work (compute time = now - tick start)."""
        self.compute.add_ns(time.monotonic_ns() - self.last_tick_ns)

    def rate_hz(self) -> float:
        if self.ticks < 2:
            return 0.0
        return (self.ticks - 1) / ((self.last_tick_ns - self.first_tick_ns) * 1e-9)

    def stats(self) -> dict:
        return {"ticks": self.ticks, "rate_hz": self.rate_hz(), "rebases": self.rebases,
                "period_error_us": self.period_error.summary(),
                "periods_over_2ms_fraction": self.period_error.fraction_above_us(1000.0),
                "compute_us": self.compute.summary()}


class StopFlag:
    """Set by SIGINT / SIGTERM (installed from the main thread); ``is_set()`` polled by the loops."""

    def __init__(self, install: bool = True):
        self._ev = threading.Event()
        if install:
            signal.signal(signal.SIGINT, self._handler)
            signal.signal(signal.SIGTERM, self._handler)

    def _handler(self, signum, frame) -> None:
        self._ev.set()

    def set(self) -> None:
        self._ev.set()

    def is_set(self) -> bool:
        return self._ev.is_set()

    def wait(self, timeout: float) -> bool:
        return self._ev.wait(timeout)
