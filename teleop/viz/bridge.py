"""The meshcat server's bridge (:class:`ViewerBridge`): ZMQ requests in, websocket messages out to every browser,
with flow control per browser (:class:`Outbox`).

meshcat's own ``ZMQWebSocketBridge`` writes every command to every websocket inside the ZMQ request, before
it answers, and tornado buffers whatever a browser has not read yet: with several browsers rendering in
software, each frame (tens to hundreds of kB) is copied once per browser while the drawing loop waits for the
answer, the buffers of a slow browser grow without bound, and a browser that closes mid-write raises inside
the request, which then never gets its answer.  Here:

* the request is answered as soon as the scene tree is updated; the websockets are written afterwards, in
  the tornado loop, so the drawing loop's answer time does not depend on the number of browsers;
* each browser has an :class:`Outbox`: one message in flight (the next is written when tornado reports the
  previous one written to the socket, whose send buffer is kept small, ``CLIENT_SNDBUF_BYTES``), and a newer
  ``set_object`` / ``set_transform`` of a path replaces the one still waiting, so a slow browser gets fewer,
  newer frames (``superseded``) and never a backlog;
* a browser that connects gets the scene through its outbox too; one that goes away is dropped without
  disturbing the others or the answer;
* any error while handling a request is answered (``error: ...``) instead of leaving the REP socket waiting.

``stats`` (a ZMQ request of its own) answers JSON: the browsers connected so far and, per browser, the
messages written and superseded.
"""

from __future__ import annotations

import collections
import json
import socket
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any

import tornado.web
import tornado.websocket
import zmq

from teleop.transport import LOOPBACK

with warnings.catch_warnings():  # meshcat imports pyzmq's deprecated zmq.eventloop.ioloop
    warnings.simplefilter("ignore", DeprecationWarning)
    from meshcat.servers import zmqserver

__all__ = ["ViewerBridge", "Outbox", "CLIENT_SNDBUF_BYTES", "COALESCED_COMMANDS"]

#: Send buffer of each browser's socket (bytes; Linux doubles it): a write counts as done when the browser's
#: side has taken most of it, so that the outbox, not the kernel, holds what a slow browser has not read.
CLIENT_SNDBUF_BYTES = 128 * 1024
#: Commands of which only the newest per path matters (meshcat replaces the object or the transform).
COALESCED_COMMANDS = frozenset({"set_object", "set_transform"})


def _related(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Whether one path is the other or under it (their commands may not be reordered)."""
    n = min(len(a), len(b))
    return a[:n] == b[:n]


class Outbox:
    """The messages one browser has yet to get, in order; a newer ``set_object`` / ``set_transform`` of a path
    replaces a waiting one of the same path unless a message after it touches that path, a parent or a child
    (meshcat's commands on unrelated paths commute, so what the browser ends up showing is unchanged)."""

    def __init__(self) -> None:
        self._pending: list[list[Any]] = []  # [command, path (tuple of names), data]
        self.superseded = 0

    def __len__(self) -> int:
        return len(self._pending)

    def put(self, command: str, path: tuple[str, ...], data: bytes) -> None:
        if command in COALESCED_COMMANDS:
            for entry in reversed(self._pending):
                if entry[0] == command and entry[1] == path:
                    entry[2] = data
                    self.superseded += 1
                    return
                if _related(entry[1], path):
                    break
        self._pending.append([command, path, data])

    def take(self) -> bytes | None:
        """The oldest waiting message, or None."""
        return self._pending.pop(0)[2] if self._pending else None


@dataclass(eq=False)
class _Browser:
    handler: Any
    outbox: Outbox = field(default_factory=Outbox)
    writing: bool = False
    written: int = 0
    closed: bool = False


def _path(raw: bytes) -> tuple[str, ...]:
    return tuple(p for p in raw.decode("utf-8").split("/") if p)


class _BrowserSocket(zmqserver.WebSocketHandler):
    """meshcat's websocket handler whose scene and frames go through the browser's outbox."""

    def open(self) -> None:
        try:
            self.stream.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF_BYTES)
        except (OSError, AttributeError):
            pass
        self.bridge.websocket_pool.add(self)
        self.bridge.add_browser(self)

    def on_close(self) -> None:
        self.bridge.websocket_pool.discard(self)
        self.bridge.remove_browser(self)


class ViewerBridge(zmqserver.ZMQWebSocketBridge):
    """meshcat's bridge bound to 127.0.0.1 (web and ZMQ) with per-browser outboxes (module docstring)."""

    def __init__(self, *args: Any, **kw: Any):
        self._browsers: dict[Any, _Browser] = {}
        self.browsers_seen = 0
        self._gone: collections.deque[dict] = collections.deque(maxlen=100)  # of the browsers that left, newest
        super().__init__(*args, **kw)

    def make_app(self) -> tornado.web.Application:
        app = tornado.web.Application([
            (r"/static/(.*)", zmqserver.StaticFileHandlerNoCache,
             {"path": zmqserver.VIEWER_ROOT, "default_filename": zmqserver.VIEWER_HTML}),
            (r"/", _BrowserSocket, {"bridge": self}),
        ])
        listen = app.listen

        def listen_loopback(port: int, address: str | None = None, **kwargs: Any):
            return listen(port, address=LOOPBACK, **kwargs)

        app.listen = listen_loopback
        return app

    # ------------------------------------------------------------------ browsers

    def add_browser(self, handler: Any) -> None:
        b = self._browsers[handler] = _Browser(handler)
        self.browsers_seen += 1
        self._put_scene(b)
        self._pump(b)

    def remove_browser(self, handler: Any) -> None:
        b = self._browsers.pop(handler, None)
        if b is not None:
            b.closed = True
            self._gone.append(self._browser_stats(b))

    def _put_scene(self, b: _Browser) -> None:
        """The whole scene tree, as meshcat's ``send_scene`` writes it, into ``b``'s outbox."""
        def walk(node: Any, path: tuple[str, ...]):
            yield path, node
            for name, child in node.items():
                yield from walk(child, path + (name,))

        for path, node in walk(self.tree, ()):
            if node.object is not None:
                b.outbox.put("set_object", path, node.object)
            for p in node.properties:
                b.outbox.put("set_property", path, p)
            if node.transform is not None:
                b.outbox.put("set_transform", path, node.transform)
            if node.animation is not None:
                b.outbox.put("set_animation", path, node.animation)

    def _pump(self, b: _Browser) -> None:
        """Write ``b``'s next message unless one is in flight."""
        if b.writing or b.closed:
            return
        data = b.outbox.take()
        if data is None:
            return
        try:
            fut = b.handler.write_message(data, binary=True)
        except tornado.websocket.WebSocketClosedError:
            self.remove_browser(b.handler)
            return
        b.writing = True
        b.written += 1
        fut.add_done_callback(lambda f: self._written(b, f))

    def _written(self, b: _Browser, fut: Any) -> None:
        b.writing = False
        if fut.cancelled() or fut.exception() is not None:  # the browser went away
            self.remove_browser(b.handler)
            return
        self._pump(b)

    def forward_to_websockets(self, frames: list[bytes]) -> None:
        """Queue a command for every browser; the writes happen after the request is answered."""
        cmd, path, data = frames
        command, p = cmd.decode("utf-8"), _path(path)
        for b in list(self._browsers.values()):
            b.outbox.put(command, p, data)
            self.ioloop.add_callback(self._pump, b)

    def send_scene(self, websocket: Any) -> None:
        b = self._browsers.get(websocket)
        if b is not None:
            self._put_scene(b)
            self._pump(b)

    # ------------------------------------------------------------------ requests

    @staticmethod
    def _browser_stats(b: _Browser) -> dict:
        return {"written": b.written, "superseded": b.outbox.superseded, "waiting": len(b.outbox)}

    def stats(self) -> dict:
        """Browsers connected now and so far; per browser (the connected ones, then the last 100 gone): messages
        written, superseded and waiting."""
        return {"browsers": len(self._browsers), "browsers_seen": self.browsers_seen,
                "per_browser": [self._browser_stats(b) for b in self._browsers.values()] + list(self._gone)}

    def handle_zmq(self, frames: list[bytes]) -> None:
        try:
            if frames and frames[0] == b"stats":
                self.zmq_socket.send(json.dumps(self.stats()).encode())
                return
            super().handle_zmq(frames)
        except Exception as exc:  # answer it: an unanswered request would leave the REP socket stuck
            print(f"teleop viz server: error handling {frames[0][:40]!r}: {exc!r}", file=sys.stderr, flush=True)
            try:
                self.zmq_socket.send(f"error: {exc!r}"[:300].encode(), zmq.NOBLOCK)
            except zmq.ZMQError:
                pass  # it was answered before the error
