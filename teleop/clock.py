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

import ctypes
import gc
import os
import signal
import sys
import threading
import time

import numpy as np

__all__ = ["SPIN_MARGIN_NS", "RateLoop", "Histogram", "StopFlag", "realtime_setup", "loop_thread_setup", "loop_cpu",
           "REALTIME_ENV"]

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


#: Real-time (SCHED_FIFO) priorities: a node's process (every thread it starts, zenoh's included,
#: inherits it) and the slave's 1 kHz loop thread above everything else.  The plant, the logger and the
#: session's monitor stay SCHED_OTHER: nothing waits for them within a tick.
RT_PRIORITY = {"slave": 50, "master": 40}
RT_LOOP_PRIORITY = 60
#: Environment variable: ``0`` turns off real-time scheduling and CPU pinning (timer slack, switch
#: interval and gc freezing stay).
REALTIME_ENV = "TELEOP_REALTIME"


def _realtime_enabled() -> bool:
    return os.environ.get(REALTIME_ENV, "1").strip().lower() not in ("0", "no", "off", "false")


#: Environment variable carrying the CPUs of the whole session to its nodes (the session pins itself
#: before it starts them, and children inherit that mask).
CPUSET_ENV = "TELEOP_CPUSET"


def _cpu_set() -> list[int]:
    env = os.environ.get(CPUSET_ENV)
    if env:
        try:
            return sorted({int(c) for c in env.split(",")})
        except ValueError:
            pass
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def loop_cpu() -> int | None:
    """The CPU reserved for the slave's loop thread (the highest allowed one), or None with < 2 CPUs."""
    cpus = _cpu_set()
    return cpus[-1] if len(cpus) >= 2 else None


def realtime_setup(role: str | None = None) -> dict:
    """Best effort: small timer slack (Linux prctl), a short GIL switch interval and, per ``role``
    (``slave``, ``master``, ``plant``, ``logger``, ``session``), CPU placement and SCHED_FIFO.

    Call it before the node opens its zenoh session (the threads zenoh starts inherit the policy and
    the CPU set).  Placement with >= 2 CPUs: the slave's loop thread gets the last CPU
    (:func:`loop_thread_setup`), every other node's threads the remaining ones, so that the 1 kHz loop
    is not preempted by the others' work.  SCHED_FIFO needs CAP_SYS_NICE (or an RLIMIT_RTPRIO): when it
    is refused the node runs SCHED_OTHER and says so in what this returns (``"scheduler"``).
    Nothing is attempted with ``TELEOP_REALTIME=0``.
    """
    applied = {"switch_interval_s": SWITCH_INTERVAL_S, "timer_slack_ns": None, "scheduler": "other",
               "cpus": None}
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if not sys.platform.startswith("linux"):
        return applied
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0) == 0:
            applied["timer_slack_ns"] = TIMER_SLACK_NS
    except (OSError, AttributeError):
        pass
    if role is None or not _realtime_enabled():
        return applied
    cpus = _cpu_set()
    cpu = loop_cpu()
    if cpu is not None:
        os.environ[CPUSET_ENV] = ",".join(map(str, cpus))
        # the slave's own threads (zenoh's, its callbacks) too: the loop's CPU runs nothing else, since
        # with a non-preemptible kernel (PREEMPT_NONE) another thread's syscall there delays its wake-up
        mask = set(cpus) - {cpu}
        try:
            os.sched_setaffinity(0, mask)
            applied["cpus"] = sorted(mask)
        except OSError:
            pass
    prio = RT_PRIORITY.get(role)
    if prio is not None:
        applied["scheduler"] = _set_fifo(prio)
    return applied


def _set_fifo(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread; the policy's name as applied."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"fifo:{priority}"
    except (AttributeError, OSError):  # PermissionError without CAP_SYS_NICE: run SCHED_OTHER
        return "other"


def thread_scheduling() -> tuple:
    """The calling thread's (policy, priority, CPU set), for :func:`restore_thread_scheduling`."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)
    except (AttributeError, OSError):
        return None


def restore_thread_scheduling(saved) -> None:
    """Put back what :func:`thread_scheduling` saw.  A loop run in-process (a test, a library call) must not
    leave the caller real-time and pinned: every process it starts afterwards would inherit SCHED_FIFO (seen:
    a headless Chromium spinning at SCHED_FIFO on the loop CPU starved everything there)."""
    if saved is None:
        return
    policy, prio, cpus = saved
    try:
        os.sched_setscheduler(0, policy, os.sched_param(prio))
    except (AttributeError, OSError):
        pass
    try:
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError):
        pass


def loop_thread_setup(realtime: bool = True, priority: int = RT_LOOP_PRIORITY) -> dict:
    """For the thread that runs a 1 kHz loop, once its node is set up: freeze the objects made so far
    out of the garbage collector's way (collections then scan only the loop's own garbage: tens of us
    instead of ms) and, when ``realtime``, move the thread to :func:`loop_cpu` at SCHED_FIFO ``priority``."""
    gc.collect()
    gc.freeze()
    applied = {"gc_frozen": gc.get_freeze_count(), "loop_cpu": None, "loop_scheduler": "other"}
    if not (realtime and _realtime_enabled()):
        return applied
    cpu = loop_cpu()
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            applied["loop_cpu"] = cpu
        except OSError:
            pass
    applied["loop_scheduler"] = _set_fifo(priority)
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
        self.work = Histogram()
        self.lateness = Histogram()  # wake-up lateness past the deadline (before any hold)
        self.first_tick_ns = 0
        self.late_ns = 0
        self.held_ns = 0
        self.holds = 0
        #: Optional ``() -> dict`` merged into :meth:`stats` (a node's own timing figures).
        self.extra_stats = None

    def wait(self, hold=None, poll=None) -> int:
        """Block until the next deadline; return the tick's start time (ns).

        ``hold(deadline_ns, now_ns) -> bool`` (optional) is polled once the deadline has passed: the
        tick keeps spinning while it answers True (the caller bounds how long; the slave waits a few
        tens of us for a master sample that is due).  ``poll()`` (optional) is called on every turn
        of the spin, before and after the deadline (the slave drains its inboxes there: a sample is
        seen within microseconds of its arrival, and no callback thread competes for the GIL).
        ``late_ns`` is the wake-up's own lateness, ``held_ns`` the time held; the period error
        counts both.
        """
        d = self.deadline
        now = time.monotonic_ns()
        rest = d - now - self.spin_margin_ns
        if rest > 0:
            time.sleep(rest * 1e-9)
        while True:
            if poll is not None:
                poll()  # a polling loop has no callbacks to let run: no syscall per turn
            else:
                time.sleep(0)  # releases the GIL: zenoh's callbacks run during the spin
            now = time.monotonic_ns()
            if now >= d:
                break
        self.late_ns = now - d
        self.lateness.add_ns(self.late_ns)
        self.held_ns = 0
        if hold is not None and hold(d, now):
            t_wake = now
            while True:
                time.sleep(0)
                if poll is not None:
                    poll()
                now = time.monotonic_ns()
                if not hold(d, now):
                    break
            self.held_ns = now - t_wake
            self.holds += 1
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

    def finished(self) -> None:
        """Mark the end of everything the tick does, bookkeeping after its output included (work time =
        now - tick start, ``work_us``); optional, for loops that do more after :meth:`done`."""
        self.work.add_ns(time.monotonic_ns() - self.last_tick_ns)

    def rate_hz(self) -> float:
        if self.ticks < 2:
            return 0.0
        return (self.ticks - 1) / ((self.last_tick_ns - self.first_tick_ns) * 1e-9)

    def stats(self) -> dict:
        d = {"ticks": self.ticks, "rate_hz": self.rate_hz(), "rebases": self.rebases, "holds": self.holds,
             "period_error_us": self.period_error.summary(),
             "periods_over_2ms_fraction": self.period_error.fraction_above_us(1000.0),
             "compute_us": self.compute.summary()}
        if self.work.n:
            d["work_us"] = self.work.summary()
        d["wake_lateness_us"] = self.lateness.summary()
        if self.extra_stats is not None:
            d.update(self.extra_stats())
        return d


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
