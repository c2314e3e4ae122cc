"""A client of meshcat's ZMQ protocol with a timeout on every request (:class:`MeshcatClient`).

Every request has a send and an answer timeout (:data:`teleop.viz.options.ZMQ_TIMEOUT_S` by default) and the
socket ``LINGER`` 0, so a dead or stuck server raises :class:`ViewerError` instead of hanging the node.
"""

from __future__ import annotations

import collections
import json
import time
from typing import Any

import umsgpack
import zmq

from teleop.viz.errors import ViewerError
from teleop.viz.options import ZMQ_TIMEOUT_S

__all__ = ["MeshcatClient"]


class MeshcatClient:
    """A client of meshcat's ZMQ protocol (``meshcat.visualizer.ViewerWindow``'s) with timeouts, usable as
    ``meshcat.Visualizer(window=client)``.

    A DEALER socket talks to the server's REP socket (an empty delimiter frame first), so that a drawing
    loop need not wait for the answer: :meth:`send` waits for it (and for any earlier one), at most
    ``timeout_s``; :meth:`send_nowait`, the per-frame path, keeps at most one request in flight and
    returns False (the caller drops that frame and draws a newer one later) while the server has not
    answered the previous one.  Any request unanswered after ``timeout_s`` raises :class:`ViewerError`,
    and the client stays failed (``failed``).  ``request_s``: send-to-answer times (s).
    """

    def __init__(self, zmq_url: str, timeout_s: float = ZMQ_TIMEOUT_S, web_url: str | None = None):
        self.zmq_url = zmq_url
        self.timeout_s = float(timeout_s)
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.SNDTIMEO, int(self.timeout_s * 1000))
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.connect(zmq_url)
        self.failed: str | None = None
        self.requests = 0
        self.busy = 0  # send_nowait calls refused because the previous request was unanswered
        self._pending: float | None = None  # perf_counter time of the request in flight
        self.request_s: collections.deque[float] = collections.deque(maxlen=100_000)
        self.web_url = web_url if web_url is not None else self._request([b"url"]).decode()

    def _fail(self, why: str) -> None:
        self.failed = f"the meshcat server at {self.zmq_url} {why}"
        raise ViewerError(self.failed)

    def _collect(self, wait_s: float) -> bytes | None:
        """The answer to the request in flight, waiting at most ``wait_s``; None if it has not come yet."""
        assert self._pending is not None
        try:
            if not self._sock.poll(max(0, int(wait_s * 1000))):
                if time.perf_counter() - self._pending > self.timeout_s:
                    self._fail(f"did not answer within {self.timeout_s:g} s")
                return None
            reply = self._sock.recv_multipart()[-1]
        except zmq.ZMQError as exc:
            self._fail(f"failed: {exc}")
        self.request_s.append(time.perf_counter() - self._pending)
        self._pending = None
        return reply

    def _wait(self) -> bytes:
        reply = self._collect(self.timeout_s)
        if reply is None:
            self._fail(f"did not answer within {self.timeout_s:g} s")
        return reply

    def _send(self, frames: list[bytes]) -> None:
        try:
            self._sock.send_multipart([b""] + frames)
        except zmq.Again:
            self._fail(f"took no request within {self.timeout_s:g} s")
        except zmq.ZMQError as exc:
            self._fail(f"failed: {exc}")
        self._pending = time.perf_counter()
        self.requests += 1

    def _request(self, frames: list[bytes]) -> bytes:
        """Send and wait for the answer (after the answer of any request in flight)."""
        if self.failed:
            raise ViewerError(self.failed)
        self.flush()
        self._send(frames)
        return self._wait()

    @staticmethod
    def _frames(command: Any) -> list[bytes]:
        d = command.lower()
        return [d["type"].encode(), d["path"].encode(), umsgpack.packb(d)]

    @staticmethod
    def _check(reply: bytes) -> None:
        if reply != b"ok":
            raise ViewerError(f"the meshcat server refused a command: {reply[:200]!r}")

    def send(self, command: Any) -> None:
        """Send one meshcat command (``SetObject``, ``SetTransform``, ``SetProperty``, ``Delete`` ...) and wait."""
        self._check(self._request(self._frames(command)))

    def send_nowait(self, command: Any) -> bool:
        """Send a command unless the previous one is still unanswered (then False: nothing sent)."""
        if self.failed:
            raise ViewerError(self.failed)
        if self._pending is not None:
            reply = self._collect(0.0)
            if reply is None:
                self.busy += 1
                return False
            self._check(reply)
        self._send(self._frames(command))
        return True

    def flush(self) -> None:
        """Wait (at most ``timeout_s``) for the answer to the request in flight, if any."""
        if self._pending is not None:
            self._check(self._wait())

    def stats(self) -> dict:
        """The server's figures of its browsers (:meth:`teleop.viz.bridge.ViewerBridge.stats`)."""
        reply = self._request([b"stats"])
        try:
            return json.loads(reply)
        except ValueError:
            raise ViewerError(f"the meshcat server answered no statistics: {reply[:200]!r}") from None

    def get_scene(self) -> str:
        """The scene as one static HTML page (meshcat's ``static_html``)."""
        return self._request([b"get_scene"]).decode()

    def close(self) -> None:
        self._sock.close(0)
