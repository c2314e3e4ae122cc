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
from typing import Any, Sequence

from teleop.results import parse_result
from teleop.transport import LOOPBACK
from teleop.viz.options import DEFAULT_RATE_HZ

__all__ = ["VizProcess", "format_viz_summary"]


class VizProcess:
    """``teleop viz`` as a child process (``teleop session --viz``; replay can use it the same way).

    ``connect``: the zenoh endpoints of the nodes to watch; ``web_port`` the
    viewer's port on 127.0.0.1 (the URL is known before the process is up).
    The process only subscribes; nothing waits for it.  :meth:`stop` returns
    a summary dict: ``exit_code``, ``url``, ``frames``, ``rate_hz``,
    ``update_ms``, ``error`` (its last stderr line when it failed).
    """

    def __init__(self, robot_file: str, connect: Sequence[str], web_port: int, rate_hz: float = DEFAULT_RATE_HZ,
                 env: dict | None = None):
        self.url = f"http://{LOOPBACK}:{int(web_port)}/static/"
        args = [sys.executable, "-m", "teleop.cli", "viz", "--robot", robot_file, "--web-port", str(int(web_port)),
                "--rate-hz", str(rate_hz)]
        for e in connect:
            args += ["--connect", e]
        self.process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self._out: list[str] = []
        self._err: collections.deque[str] = collections.deque(maxlen=50)
        self._threads = [threading.Thread(target=self._drain, args=(self.process.stdout, self._out), daemon=True),
                         threading.Thread(target=self._drain, args=(self.process.stderr, self._err), daemon=True)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _drain(pipe: Any, into: Any) -> None:
        for line in iter(pipe.readline, ""):
            into.append(line.rstrip("\n"))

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
        out = {"exit_code": p.returncode, "url": self.url, "frames": res.get("frames"), "rate_hz": res.get("rate_hz"),
               "frame_interval_ms": res.get("frame_interval_ms"),
               "update_ms": res.get("update_ms"), "request_ms": res.get("request_ms"),
               "update_cpu_ms": res.get("update_cpu_ms"), "error": None}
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
