"""The meshcat server: the ZMQ/WebSocket bridge (:class:`teleop.viz.bridge.ViewerBridge`) as a child process
bound to 127.0.0.1 only.

meshcat's own ``meshcat-server`` listens on every interface (tornado's ``listen(port)`` without an address);
here both the web server and the ZMQ socket bind 127.0.0.1.  :class:`MeshcatServer` starts
``python -m teleop.viz.server`` (the body :func:`serve_main`), reads the URLs it prints, drains its pipes, and
returns only once the page serves (a GET of ``/static/`` answering 200: the port is bound before the server's
loop runs).  The child dies with its parent (``PR_SET_PDEATHSIG`` and a parent poll).
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import os
import select
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from typing import Any, Sequence

import tornado.ioloop

from teleop.transport import LOOPBACK
from teleop.viz.bridge import ViewerBridge
from teleop.viz.errors import ViewerError

__all__ = ["MeshcatServer", "serve_main", "page_serves", "SERVER_START_TIMEOUT_S"]

#: How long the meshcat server may take to print its URLs and serve its page (s).
SERVER_START_TIMEOUT_S = 60.0
#: Between two GETs of the page while the server starts (s).
_HTTP_POLL_S = 0.05

_PR_SET_PDEATHSIG = 1


#: GETs straight to the server: never through a proxy of the environment (``http_proxy``)
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def page_serves(url: str, timeout_s: float = 1.0) -> bool:
    """Whether a GET of ``url`` answers 200 within ``timeout_s``."""
    try:
        with _DIRECT.open(url, timeout=timeout_s) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def serve_main(argv: Sequence[str]) -> int:
    """Body of the meshcat server process: meshcat's bridge bound to 127.0.0.1 (web and ZMQ).

    Prints ``zmq_url=...`` and ``web_url=...`` on stdout, then serves until
    its parent (``--parent-pid``) is gone or it gets SIGINT/SIGTERM.
    """
    p = argparse.ArgumentParser(prog="teleop.viz server")
    p.add_argument("--web-port", type=int, default=0, help="0: the first free port from 7000")
    p.add_argument("--zmq-port", type=int, default=0, help="0: the first free port from 6000")
    p.add_argument("--parent-pid", type=int, default=0)
    a = p.parse_args(list(argv))
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if a.parent_pid and os.getppid() != a.parent_pid:
        return 0  # the parent died before the death signal was armed
    zmq_url = f"tcp://{LOOPBACK}:{a.zmq_port}" if a.zmq_port else None
    try:
        bridge = ViewerBridge(zmq_url=zmq_url, host=LOOPBACK, port=a.web_port or None)
    except OSError as exc:
        print(f"error=cannot listen on {LOOPBACK}:{a.web_port}: {exc}", flush=True)
        return 2
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)

    def _stop(*_: Any) -> None:
        tornado.ioloop.IOLoop.current().add_callback_from_signal(tornado.ioloop.IOLoop.current().stop)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if a.parent_pid:
        def _check_parent() -> None:
            if os.getppid() != a.parent_pid:
                tornado.ioloop.IOLoop.current().stop()

        tornado.ioloop.PeriodicCallback(_check_parent, 500).start()
    bridge.run()
    return 0


def _web_port_of(url: str) -> int:
    return int(url.rstrip("/").split(":")[-1].split("/")[0])


class MeshcatServer:
    """A meshcat server as a child process, bound to 127.0.0.1 (module docstring).

    ``web_port`` / ``zmq_port`` 0 take the first free port from 7000 / 6000.
    Returns once the page serves; raises :class:`ViewerError` when the server
    exits, cannot listen, or does not serve within ``start_timeout_s``.
    Attributes after start: ``web_url`` (``http://127.0.0.1:<port>/static/``),
    ``zmq_url``, ``web_port``, ``process``.
    """

    def __init__(self, web_port: int = 0, zmq_port: int = 0, start_timeout_s: float = SERVER_START_TIMEOUT_S):
        cmd = [sys.executable, "-u", "-m", "teleop.viz.server", "--web-port", str(int(web_port)),
               "--zmq-port", str(int(zmq_port)), "--parent-pid", str(os.getpid())]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=20)
        lines: dict[str, str] = {}
        t_end = time.monotonic() + start_timeout_s
        buf = b""
        out = self.process.stdout
        assert out is not None
        while "web_url" not in lines:
            left = t_end - time.monotonic()
            if left <= 0:
                self.close()
                raise ViewerError(f"the meshcat server printed no URL within {start_timeout_s:g} s")
            r, _, _ = select.select([out], [], [], min(left, 0.2))
            if r:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    err = self.process.stderr.read().decode(errors="replace").strip() if self.process.stderr else ""
                    self.process.wait()
                    raise ViewerError(f"the meshcat server exited with status {self.process.returncode} "
                                      f"before serving: {err[-400:]}")
                buf += chunk
                *done, buf = buf.split(b"\n")
                for ln in done:
                    k, _, v = ln.decode(errors="replace").strip().partition("=")
                    if k == "error":
                        self.close()
                        raise ViewerError(f"the meshcat server: {v}")
                    lines[k] = v
        self.zmq_url, self.web_url = lines["zmq_url"], lines["web_url"]
        self.web_port = _web_port_of(self.web_url)
        # drain both pipes so that the server never blocks on a full one
        for pipe, keep in ((out, None), (self.process.stderr, self._stderr_tail)):
            threading.Thread(target=self._drain, args=(pipe, keep), daemon=True).start()
        while not page_serves(self.web_url, max(0.05, min(1.0, t_end - time.monotonic()))):
            if self.process.poll() is not None:
                raise ViewerError(f"the meshcat server exited with status {self.process.returncode} before "
                                  f"serving its page: {self.stderr_tail()[-400:]}")
            if time.monotonic() >= t_end:
                self.close()
                raise ViewerError(f"the meshcat server's page {self.web_url} did not answer within "
                                  f"{start_timeout_s:g} s")
            time.sleep(_HTTP_POLL_S)

    @staticmethod
    def _drain(pipe: Any, keep: collections.deque | None) -> None:
        for raw in iter(pipe.readline, b""):
            if keep is not None:
                keep.append(raw.decode(errors="replace").rstrip())

    def alive(self) -> bool:
        return self.process.poll() is None

    def stderr_tail(self) -> str:
        return " | ".join(self._stderr_tail)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the server (SIGTERM, then SIGKILL after ``timeout_s``)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


if __name__ == "__main__":
    raise SystemExit(serve_main(sys.argv[1:]))
