"""``teleop viz``: a meshcat scene of the robot, driven by the pipeline's messages.

The scene (:mod:`teleop.viz.scene`; world = the base URDF's root, m) shows the rigid base from its URDF
(Pinocchio's meshcat visualiser), every backbone of the continuum robot as a tube (secondaries magenta
``COLOR_SECONDARY``, primaries yellow ``COLOR_PRIMARY``) with its disks and the true tip triad, the operator's
scaled target (green ball and triad), the tracker's measurement (cyan cube) and, with ``--compensate``, the
estimated tip force (orange arrow) and the uncompensated prediction (red ball).

What drives it, newest message per topic (:class:`VizNode`, :mod:`teleop.viz.node`):

* ``plant/state``: the true bending vectors, the tip, and the plant's applied base joints (``base_q``);
* ``slave/q_cmd``: the target pose; ``plant/tracker``: the tracker's pose;
* ``slave/base_cmd``: the base joints when the state carries none and the command holds the base's ``nq``
  values (else the base stays at its home, mid-range, where a session starts it);
* ``slave/status``: with compensation, the estimated force and the predicted deflection.

Three ways to run it:

* ``teleop viz`` (:func:`run_viz`): a node that only subscribes (a zenoh ring of one sample per topic) and
  draws at ``--rate-hz`` (default 30 Hz), never queueing frames and never waiting for the server;
* in-process (replay): a :class:`RobotScene` wrapped in a :class:`VizNode`, ``start()`` it, hand it every
  message with ``submit_payload(topic, payload)`` (raw bytes as on zenoh) or ``submit(topic, decoded)``;
  ``stop()`` returns the statistics;
* as a child process, :class:`VizProcess` (what ``teleop session --viz`` runs): the control loop never waits
  for it, and if it dies the session goes on; it says when its page serves (``ready``, ``when_ready``).

The meshcat server (:class:`MeshcatServer`, :mod:`teleop.viz.server`) is a child that dies with its parent,
bound to 127.0.0.1 only and handed out once its page serves; its bridge (:mod:`teleop.viz.bridge`) answers each
request before it writes to the browsers, and gives each browser the newest frame when it has taken the last
one, so any number of browsers stall neither the server nor the drawing loop.  Every request of
:class:`MeshcatClient` has a timeout (``ZMQ_TIMEOUT_S``), so a dead or stuck server raises :class:`ViewerError`
instead of hanging the node.  Meshes: :mod:`teleop.viz.meshes`; pictures of the live page:
:func:`chromium_screenshot` (:mod:`teleop.viz.screenshot`, headless Chromium over the DevTools protocol;
``teleop viz --screenshot``).

A light face.  The names of :mod:`~teleop.viz.options`, :mod:`~teleop.viz.process`,
:mod:`~teleop.viz.screenshot` and :class:`ViewerError` are imported here; the heavy ones (``_HEAVY``: the
server, client, scene and node, which import meshcat, tornado, zmq and Pinocchio's visualiser) are imported
from their module on first use (``teleop.viz.RobotScene`` or ``from teleop.viz import RobotScene``).  Measured
with ``python -X importtime``: those modules add 0.18 s to the face's 0.51 s (0.43 s of it cbr's), in wall time
0.81 s against 0.56 s; ``teleop session --viz`` (which only starts :class:`VizProcess`) and every ``teleop``
command (whose parser takes :func:`add_viz_args`) do not pay for them.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from teleop.viz.errors import ViewerError
from teleop.viz.options import DEFAULT_RATE_HZ, ZMQ_TIMEOUT_S, VizOptions, add_viz_args, options_from_args
from teleop.viz.process import VizProcess, format_viz_summary
from teleop.viz.screenshot import chromium_screenshot

if TYPE_CHECKING:
    from teleop.viz.client import MeshcatClient
    from teleop.viz.node import VizNode, run_viz
    from teleop.viz.scene import COLOR_PRIMARY, COLOR_SECONDARY, RobotScene
    from teleop.viz.server import MeshcatServer

__all__ = [
    "ViewerError",
    "VizOptions",
    "MeshcatServer",
    "MeshcatClient",
    "RobotScene",
    "VizNode",
    "VizProcess",
    "run_viz",
    "add_viz_args",
    "options_from_args",
    "format_viz_summary",
    "chromium_screenshot",
    "COLOR_SECONDARY",
    "COLOR_PRIMARY",
    "ZMQ_TIMEOUT_S",
    "DEFAULT_RATE_HZ",
]

#: The heavy names of the face and the module each is imported from on first use.
_HEAVY = {
    "MeshcatServer": "server",
    "MeshcatClient": "client",
    "RobotScene": "scene",
    "COLOR_SECONDARY": "scene",
    "COLOR_PRIMARY": "scene",
    "VizNode": "node",
    "run_viz": "node",
}


def __getattr__(name: str) -> Any:
    module = _HEAVY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HEAVY))
