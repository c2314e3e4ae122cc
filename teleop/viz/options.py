"""``teleop viz``'s settings: the drawing rate, the ZMQ timeout, the command-line flags and their checks.

Light on purpose (no meshcat, zmq or tornado): ``teleop``'s argument parser and :mod:`teleop.viz.process`
import it.
"""

from __future__ import annotations

import argparse
import os
import shutil
from dataclasses import dataclass

from cbr.robots import DEFAULT_ROBOT
from teleop.errors import TeleopError

__all__ = ["VizOptions", "add_viz_args", "options_from_args", "DEFAULT_RATE_HZ", "ZMQ_TIMEOUT_S", "READY_PREFIX"]

#: Drawing rate (Hz) of the scene's loop.
DEFAULT_RATE_HZ = 30.0
#: The line ``teleop viz`` prints (stdout) once its page serves and its scene is loaded, the URL after it.
READY_PREFIX = "teleop viz: viewer at "
#: Send and receive timeout of every ZMQ request to the meshcat server (s).
ZMQ_TIMEOUT_S = 2.0


@dataclass
class VizOptions:
    """``teleop viz`` options: robot file, drawing rate (Hz), web port (0: first free from 7000), run time (s),
    a PNG to write of the live page (``screenshot``), whether to draw the base's visuals (``base_geometry``)."""

    robot_file: str = DEFAULT_ROBOT
    rate_hz: float = DEFAULT_RATE_HZ
    web_port: int = 0
    seconds: float | None = None
    zmq_timeout_s: float = ZMQ_TIMEOUT_S
    screenshot: str | None = None
    base_geometry: bool = True


def add_viz_args(p: argparse.ArgumentParser) -> None:
    """``teleop viz``'s own flags (the transport's are added by :func:`teleop.transport.add_transport_args`)."""
    p.add_argument("--robot", default=DEFAULT_ROBOT, metavar="FILE")
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="drawing rate (default %(default)g Hz)")
    p.add_argument("--web-port", type=int, default=0, metavar="PORT",
                   help="meshcat's web port on 127.0.0.1 (default: the first free one from 7000)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until SIGINT)")
    p.add_argument("--screenshot", metavar="FILE.png", default=None,
                   help="write a picture of the live page (headless chromium) once the first state is drawn; "
                        "the viewer goes on (with --seconds it ends after both)")
    p.add_argument("--no-base-geometry", dest="base_geometry", action="store_false",
                   help="do not draw the base's (the stage's) visuals")


def options_from_args(a: argparse.Namespace) -> VizOptions:
    """The parsed flags as :class:`VizOptions`; raises :class:`TeleopError` on an out-of-range value."""
    if not (0 < a.rate_hz <= 1000):
        raise TeleopError(f"--rate-hz {a.rate_hz}: expected 0 < rate <= 1000")
    if not (0 <= a.web_port <= 65535):
        raise TeleopError(f"--web-port {a.web_port}: expected 0 (any) or a TCP port")
    if a.seconds is not None and not (a.seconds > 0):
        raise TeleopError(f"--seconds {a.seconds}: expected > 0")
    shot = getattr(a, "screenshot", None)
    if shot is not None:
        folder = os.path.dirname(os.path.abspath(shot))
        if not shot.lower().endswith(".png"):
            raise TeleopError(f"--screenshot {shot}: expected a .png file")
        if not os.path.isdir(folder):
            raise TeleopError(f"--screenshot {shot}: no directory {folder}")
        if shutil.which("chromium") is None:
            raise TeleopError("--screenshot needs chromium (the Debian package `chromium`)")
    return VizOptions(a.robot, a.rate_hz, a.web_port, a.seconds, screenshot=shot,
                      base_geometry=getattr(a, "base_geometry", True))
