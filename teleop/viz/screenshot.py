"""Pictures of the viewer: headless Chromium with software WebGL (:func:`chromium_screenshot`)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile

from teleop.viz.errors import ViewerError

__all__ = ["chromium_screenshot", "CHROMIUM_ARGS"]

#: Headless Chromium's options for a software-WebGL screenshot (no GPU, no network but the page's).
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync")


def chromium_screenshot(url: str, png: str, size: tuple[int, int] = (800, 600), budget_ms: int = 8000,
                        chromium: str = "chromium", timeout_s: float = 90.0, live: bool = False) -> None:
    """Open ``url`` in headless Chromium (software WebGL) and write a ``size`` (px) PNG screenshot to ``png``.

    ``budget_ms``: the page's virtual time before the picture (the scene arrives over the websocket).  A
    scene being updated (``live``) never lets virtual time run out: then ``budget_ms`` is Chromium's
    ``--timeout`` in real time.  Raises :class:`ViewerError` when Chromium is missing or writes no picture.
    """
    exe = shutil.which(chromium)
    if exe is None:
        raise ViewerError(f"{chromium} not found (the Debian package `chromium`)")
    if os.path.exists(png):
        os.remove(png)
    with tempfile.TemporaryDirectory() as prof:
        cmd = [exe, *CHROMIUM_ARGS, f"--user-data-dir={prof}", f"--window-size={size[0]},{size[1]}",
               (f"--timeout={int(budget_ms)}" if live else f"--virtual-time-budget={int(budget_ms)}"),
               f"--screenshot={png}", url]
        # its own process group, output to a file: on a timeout the whole group is killed (Chromium's zygote
        # and renderer children would otherwise keep a pipe open and a communicate() waiting forever)
        with tempfile.TemporaryFile(mode="w+") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
            try:
                rc = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                rc = None
            finally:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)  # leftovers too, after a normal exit
                except ProcessLookupError:
                    pass
                proc.wait()
            err.seek(0)
            stderr = err.read()
        if rc is None:
            raise ViewerError(f"chromium took more than {timeout_s:g} s for a screenshot of {url}")
    if not os.path.exists(png):
        raise ViewerError(f"chromium wrote no screenshot of {url} (status {rc}): {stderr.strip()[-300:]}")
