"""Pictures of the live viewer: headless Chromium driven over the DevTools protocol (:func:`chromium_screenshot`).

Chromium's own ``--screenshot`` cannot wait for a scene that arrives over a websocket (with
``--virtual-time-budget`` a page whose websocket keeps bringing frames never lets virtual time run out; with a
real-time ``--timeout`` the picture is taken whenever the timer fires, often of the empty default scene).  Here
Chromium runs with ``--remote-debugging-pipe`` (DevTools messages on its file descriptors 3 and 4: no port is
opened), and the picture is taken once the page's meshcat viewer holds the object at ``drawn_path`` (by default
the continuum robot's) and has rendered it: ``Runtime.evaluate`` polls the viewer's scene tree, two animation
frames let it render, then ``Page.captureScreenshot``.

Light on purpose (no meshcat, zmq or tornado): ``teleop viz --screenshot`` and the tests import it.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import signal
import tempfile
import threading
import time
from typing import Any, Callable

from teleop.viz.errors import ViewerError

__all__ = ["chromium_screenshot", "ScreenshotJob", "CHROMIUM_ARGS", "DRAWN_PATH", "SCREENSHOT_TIMEOUT_S",
           "SCREENSHOT_STATE_WAIT_S"]

#: Headless Chromium's options for software WebGL (no GPU, no network but the page's).
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--mute-audio")
#: The meshcat path whose object the page must hold before the picture: the continuum robot
#: (``teleop.viz.scene.NODE_CONTINUUM`` under meshcat's root).
DRAWN_PATH = "/meshcat/cbr/continuum"
#: How long a picture may take, Chromium's start included (s).
SCREENSHOT_TIMEOUT_S = 60.0
#: How long ``teleop viz --screenshot`` waits for a frame drawn from a plant state before it takes the picture
#: of the scene as it is (s).
SCREENSHOT_STATE_WAIT_S = 10.0
#: Between two looks at the page's scene (s).
_POLL_S = 0.1

#: True once the viewer's scene tree holds an object with content at the path (an array of names); the tree
#: is walked without creating nodes (meshcat's ``find`` would create them).
_DRAWN_JS = """(() => {
  try {
    let n = viewer.scene_tree;
    for (const k of %s) { n = n.children[k]; if (n === undefined) return false; }
    const o = n.object;
    return o !== undefined && (o.children.length > 0 || o.geometry !== undefined);
  } catch (e) { return false; }
})()"""
#: Resolves after two animation frames (meshcat renders a changed scene on the next one).
_RENDERED_JS = "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(true))))"
#: Hides meshcat's control panel (its "Open Controls" bar would cover the scene's top right).
_HIDE_CONTROLS_JS = "for (const e of document.querySelectorAll('.dg.main')) e.style.display = 'none'; true"


class _Cancelled(Exception):
    pass


class _DevTools:
    """Chromium's DevTools protocol over its pipe: JSON messages ended by a NUL byte, answers matched by id.
    ``cancel()`` true ends a wait (``_Cancelled``)."""

    def __init__(self, write_fd: int, read_fd: int, cancel: Callable[[], bool] | None):
        self._w, self._r = write_fd, read_fd
        self._buf = b""
        self._id = 0
        self.cancel = cancel or (lambda: False)

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             deadline: float = float("inf")) -> dict:
        self._id += 1
        m: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            m["sessionId"] = session
        data = json.dumps(m).encode() + b"\0"
        while data:
            data = data[os.write(self._w, data):]
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                r = json.loads(raw)
                if r.get("id") == self._id:
                    if "error" in r:
                        raise ViewerError(f"chromium refused {method}: {r['error'].get('message', r['error'])}")
                    return r.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(method)
            if self.cancel():
                raise _Cancelled
            ready, _, _ = select.select([self._r], [], [], min(left, _POLL_S))
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise ViewerError(f"chromium exited during {method}")
                self._buf += chunk


def _high_fd(fd: int) -> int:
    """A close-on-exec copy of ``fd`` numbered 10 or above (so that putting the pipes on 3 and 4 in the child
    never overwrites one with the other)."""
    out = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return out


def chromium_screenshot(url: str, png: str, size: tuple[int, int] = (800, 600), *, chromium: str = "chromium",
                        timeout_s: float = SCREENSHOT_TIMEOUT_S, drawn_path: str | None = DRAWN_PATH,
                        hide_controls: bool = True, cancel: Callable[[], bool] | None = None) -> None:
    """Open ``url`` in headless Chromium (software WebGL) and write a ``size`` (px) PNG of the page to ``png``.

    The picture is taken once the page's meshcat viewer holds the object at ``drawn_path`` (a meshcat path;
    None: at once after loading) and has rendered it, so a live scene is pictured with the robot drawn.
    ``hide_controls``: without meshcat's control panel.  Raises :class:`ViewerError` when Chromium is missing,
    fails, or the page shows no such object within ``timeout_s``, or ``cancel()`` became true; Chromium and its
    children (its own process group) are killed on every way out.
    """
    exe = shutil.which(chromium)
    if exe is None:
        raise ViewerError(f"{chromium} not found (the Debian package `chromium`)")
    deadline = time.monotonic() + timeout_s
    cmd_r, cmd_w = (_high_fd(fd) for fd in os.pipe())
    out_r, out_w = (_high_fd(fd) for fd in os.pipe())
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as prof, tempfile.TemporaryFile(mode="w+") as err:
        args = [exe, *CHROMIUM_ARGS, f"--user-data-dir={prof}", f"--window-size={size[0]},{size[1]}",
                "--remote-debugging-pipe", "about:blank"]
        # Chromium reads DevTools commands on fd 3 and writes on fd 4; posix_spawn puts the pipes there (every
        # other descriptor of this process is close-on-exec) and starts it in a session of its own
        try:
            pid = os.posix_spawn(exe, args, dict(os.environ), setsid=True, file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
                (os.POSIX_SPAWN_DUP2, err.fileno(), 2),
                (os.POSIX_SPAWN_DUP2, cmd_r, 3),
                (os.POSIX_SPAWN_DUP2, out_w, 4)])
        except OSError as exc:
            os.close(cmd_w)
            os.close(out_r)
            raise ViewerError(f"cannot start {exe}: {exc}") from None
        finally:
            os.close(cmd_r)
            os.close(out_w)
        what = "starting"
        try:
            dt = _DevTools(cmd_w, out_r, cancel)
            page = next((t for t in dt.call("Target.getTargets", deadline=deadline)["targetInfos"]
                         if t.get("type") == "page"), None)
            if page is None:
                raise ViewerError("chromium opened no page")
            s = dt.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True},
                        deadline=deadline)["sessionId"]
            dt.call("Emulation.setDeviceMetricsOverride", {"width": int(size[0]), "height": int(size[1]),
                                                           "deviceScaleFactor": 1, "mobile": False},
                    session=s, deadline=deadline)
            what = "loading the page"
            nav = dt.call("Page.navigate", {"url": url}, session=s, deadline=deadline)
            if nav.get("errorText"):
                raise ViewerError(f"chromium cannot load {url}: {nav['errorText']}")
            if drawn_path is not None:
                what = f"waiting for {drawn_path} on the page"
                names = json.dumps([p for p in drawn_path.split("/") if p] + ["<object>"])
                probe = {"expression": _DRAWN_JS % names, "returnByValue": True}
                while not dt.call("Runtime.evaluate", probe, session=s, deadline=deadline)["result"].get("value"):
                    if time.monotonic() + _POLL_S >= deadline:
                        raise TimeoutError
                    if dt.cancel():
                        raise _Cancelled
                    time.sleep(_POLL_S)
            what = "rendering"
            if hide_controls:
                dt.call("Runtime.evaluate", {"expression": _HIDE_CONTROLS_JS}, session=s, deadline=deadline)
            dt.call("Runtime.evaluate", {"expression": _RENDERED_JS, "awaitPromise": True}, session=s,
                    deadline=deadline)
            what = "capturing"
            data = dt.call("Page.captureScreenshot", {"format": "png"}, session=s, deadline=deadline)["data"]
            tmp = png + ".tmp"
            with open(tmp, "wb") as fh:
                fh.write(base64.b64decode(data))
            os.replace(tmp, png)
        except TimeoutError:
            raise ViewerError(f"chromium took more than {timeout_s:g} s for a screenshot of {url} ({what})") from None
        except _Cancelled:
            raise ViewerError(f"the screenshot of {url} was cancelled ({what})") from None
        except (OSError, ValueError, KeyError) as exc:
            err.seek(0)
            tail = err.read().strip()[-300:]
            raise ViewerError(f"chromium failed {what} for a screenshot of {url}: {exc} {tail}".strip()) from None
        finally:
            os.close(cmd_w)
            os.close(out_r)
            try:
                os.killpg(pid, signal.SIGKILL)  # Chromium's zygote and renderers too
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)


class ScreenshotJob:
    """:func:`chromium_screenshot` of ``url`` to ``png`` in a thread of its own, once ``ready`` is set (the first
    frame drawn from a plant state) or after ``wait_s``, whichever comes first (``teleop viz --screenshot``).

    ``done`` is set when it ended; then ``error`` is None (the picture is written) or why not, and
    ``with_state`` says whether ``ready`` was set.  :meth:`cancel` stops it (and its Chromium) and waits.
    """

    def __init__(self, url: str, png: str, ready: threading.Event, wait_s: float = SCREENSHOT_STATE_WAIT_S,
                 **kw: Any):
        self.url, self.png = url, png
        self.done = threading.Event()
        self.error: str | None = None
        self.with_state: bool | None = None
        self._ready, self._wait_s, self._kw = ready, float(wait_s), kw
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, name="screenshot", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            t_end = time.monotonic() + self._wait_s
            while not self._ready.wait(_POLL_S) and time.monotonic() < t_end:
                if self._cancel.is_set():
                    raise ViewerError(f"the screenshot of {self.url} was cancelled (waiting for a state)")
            self.with_state = self._ready.is_set()
            chromium_screenshot(self.url, self.png, cancel=self._cancel.is_set, **self._kw)
        except ViewerError as exc:
            self.error = str(exc)
        finally:
            self.done.set()

    def cancel(self, timeout_s: float = 10.0) -> None:
        """Stop it if still running and wait for its thread (Chromium killed) at most ``timeout_s``."""
        self._cancel.set()
        self._thread.join(timeout_s)

    def result(self) -> dict:
        """``file``, ``error`` (None when written) and ``with_state``, for the node's statistics."""
        return {"file": self.png, "error": self.error if self.done.is_set() else "not taken",
                "with_state": self.with_state}
