"""``teleop viz`` as a child process (:class:`VizProcess`, what ``teleop session --viz`` runs) and its line in
a session's summary (:func:`format_viz_summary`).

Light on purpose (no meshcat, zmq or tornado): the parent only starts ``python -m teleop.cli viz``.
"""

from __future__ import annotations

import collections
import signal
import subprocess
import sys
import threading
from typing import Any, Callable, Sequence

from teleop.results import parse_result
from teleop.transport import LOOPBACK
from teleop.viz.options import DEFAULT_RATE_HZ, READY_PREFIX

__all__ = ["VizProcess", "format_viz_summary"]


class VizProcess:
    """``teleop viz`` as a child process (``teleop session --viz``; replay can use it the same way).

    ``connect``: the zenoh endpoints of the nodes to watch; ``web_port`` the
    viewer's port on 127.0.0.1 (``url`` is known before the process is up;
    the page serves once ``ready``: :meth:`wait_ready`, :meth:`when_ready`).
    ``screenshot``: a PNG of the live page once the first state is drawn
    (``teleop viz --screenshot``); ``base_geometry`` False: without the
    stage's visuals.  The process only subscribes; nothing waits for it.
    :meth:`stop` returns a summary dict: ``exit_code``, ``url``, ``ready``,
    ``frames``, ``rate_hz``, ``update_ms``, ``browsers``, ``screenshot``,
    ``error`` (its last stderr line when it failed).
    """

    def __init__(self, robot_file: str, connect: Sequence[str], web_port: int, rate_hz: float = DEFAULT_RATE_HZ,
                 env: dict | None = None, screenshot: str | None = None, base_geometry: bool = True):
        self.url = f"http://{LOOPBACK}:{int(web_port)}/static/"
        args = [sys.executable, "-m", "teleop.cli", "viz", "--robot", robot_file, "--web-port", str(int(web_port)),
                "--rate-hz", str(rate_hz)]
        if screenshot:
            args += ["--screenshot", screenshot]
        if not base_geometry:
            args += ["--no-base-geometry"]
        for e in connect:
            args += ["--connect", e]
        self._ready = threading.Event()
        self._lock = threading.Lock()
        self._on_ready: list[Callable[[str], None]] = []
        self.process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self._out: list[str] = []
        self._err: collections.deque[str] = collections.deque(maxlen=50)
        self._threads = [threading.Thread(target=self._drain, args=(self.process.stdout, self._out, True),
                                          daemon=True),
                         threading.Thread(target=self._drain, args=(self.process.stderr, self._err), daemon=True)]
        for t in self._threads:
            t.start()

    def _drain(self, pipe: Any, into: Any, watch: bool = False) -> None:
        for line in iter(pipe.readline, ""):
            line = line.rstrip("\n")
            into.append(line)
            if watch and not self._ready.is_set() and line.startswith(READY_PREFIX):
                with self._lock:
                    self._ready.set()
                    callbacks, self._on_ready = self._on_ready, []
                for cb in callbacks:
                    cb(self.url)

    @property
    def ready(self) -> bool:
        """True once the viewer's page serves (``teleop viz`` printed its URL)."""
        return self._ready.is_set()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` for the page to serve; whether it does."""
        return self._ready.wait(timeout_s)

    def when_ready(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(url)`` once the page serves: at once if it already does, else from the thread that
        reads the process's output (so it must be quick: print the URL, set an event).  Never called if the
        process ends first."""
        with self._lock:
            if not self._ready.is_set():
                self._on_ready.append(callback)
                return
        callback(self.url)

    @property
    def pid(self) -> int:
        return self.process.pid

    def interrupt(self) -> None:
        """Send SIGINT (when still running) without waiting."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)

    def stop(self, timeout_s: float = 3.0) -> dict:
        """SIGINT, wait ``timeout_s`` (then SIGKILL); the summary dict (class docstring)."""
        p = self.process
        if p.poll() is None:
            self.interrupt()
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for t in self._threads:
            t.join(1.0)
        res = parse_result(self._out)
        err = [ln for ln in self._err if ln.strip()]
        out = {"exit_code": p.returncode, "url": self.url, "ready": self.ready, "frames": res.get("frames"),
               "rate_hz": res.get("rate_hz"), "frame_interval_ms": res.get("frame_interval_ms"),
               "update_ms": res.get("update_ms"), "request_ms": res.get("request_ms"),
               "update_cpu_ms": res.get("update_cpu_ms"), "browsers": res.get("browsers"),
               "screenshot": res.get("screenshot"), "error": None}
        if p.returncode != 0:
            out["error"] = err[-1] if err else (f"killed by signal {-p.returncode}" if p.returncode < 0
                                                 else f"exit status {p.returncode}")
        return out


def format_viz_summary(v: dict) -> str:
    """One line of ``teleop session``'s summary for the viz process."""
    if v.get("exit_code") == 0:
        hz = v.get("rate_hz")
        upd = (v.get("update_ms") or {}).get("p50")
        return (f"{v.get('url')}  {v.get('frames')} frames, "
                f"{'n/a' if hz is None else f'{hz:.1f}'} Hz, update p50 {'n/a' if upd is None else f'{upd:.2f}'} ms")
    return f"{v.get('url')}  viz process ended with status {v.get('exit_code')} ({v.get('error')}); control went on"
