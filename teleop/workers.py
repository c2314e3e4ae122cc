"""Worker processes beside a node: heavy periodic work (the loaded truth, the compensator) runs in a spawned
process of its own so that it never holds the node's GIL, and exchanges latest values with the node's loop
through shared memory (:class:`SeqBlock`, a seqlock: no lock on the loop's side)."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

__all__ = ["SeqBlock", "SpawnedWorker", "Pacer", "worker_process_setup"]


def worker_process_setup() -> None:
    """First thing in a worker: normal priority (a child of a real-time node inherits SCHED_FIFO; this work
    must never preempt a 1 kHz loop) on every CPU (where it shares one with a real-time loop, the loop
    preempts it at once)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (AttributeError, OSError):
        pass


class SeqBlock:
    """A seqlock over a shared array of doubles: one writer, any readers, no lock for the reader.

    Layout: [sequence, values...]; the writer makes the sequence odd, writes, makes it even; a reader
    retries while it is odd or changed under it.
    """

    def __init__(self, arr):
        self.a = arr
        self.last = (0.0, [0.0] * (len(arr) - 1))  # the last consistent read

    def write(self, values) -> None:
        a = self.a
        s = a[0]
        a[0] = s + 1.0
        for i, v in enumerate(values, start=1):
            a[i] = v
        a[0] = s + 2.0

    def read(self) -> tuple[float, list[float]]:
        """(sequence, values); after 1000 torn attempts (a writer stopped mid-write) the last
        consistent read, so that a reader never spins for long."""
        a = self.a
        n = len(a)
        for _ in range(1000):
            s = a[0]
            if int(s) % 2 == 0:
                vals = a[1:n]
                if a[0] == s:
                    self.last = (s, vals)
                    return s, vals
        return self.last


class SpawnedWorker:
    """A spawned worker process ``target(inputs, outputs, stop, *args)`` with shared ``inputs`` and ``outputs``
    (doubles, each behind a :class:`SeqBlock`) and a stop flag.  Subclasses call ``__init__`` and use
    ``self._sin`` / ``self._sout``."""

    def __init__(self, target, name: str, n_in: int, n_out: int, args: tuple):
        self._ctx = mp.get_context("spawn")
        self._in = self._ctx.RawArray("d", 1 + n_in)
        self._out = self._ctx.RawArray("d", 1 + n_out)
        self._stop = self._ctx.RawValue("b", 0)
        self._target, self._name, self._args = target, name, args
        self._sin, self._sout = SeqBlock(self._in), SeqBlock(self._out)
        self._proc = None

    def start(self):
        self._proc = self._ctx.Process(target=self._target, args=(self._in, self._out, self._stop) + self._args,
                                       name=self._name, daemon=True)
        self._proc.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.value = 1
        if self._proc is not None:
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.terminate()


class Pacer:
    """A worker's period: :meth:`wait` sleeps to the next absolute deadline ``rate_hz`` after the last one; an
    overrun re-bases the schedule (no burst of catch-up steps)."""

    def __init__(self, rate_hz: float):
        self.period_s = 1.0 / rate_hz
        self._next = time.monotonic()

    def wait(self) -> None:
        self._next += self.period_s
        d = self._next - time.monotonic()
        if d > 0:
            time.sleep(d)
        else:
            self._next = time.monotonic()
