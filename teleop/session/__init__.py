"""``teleop session``: master, slave and plant (and the logger) as processes, a monitor, a summary.

* :mod:`teleop.session.launcher`: :func:`run_session` starts and stops the node processes
  (:class:`SessionOptions`);
* :mod:`teleop.session.monitor`: :class:`Monitor`, subscribed to every topic of the robot, accumulates
  latency, tracking and message figures;
* :mod:`teleop.session.summary`: :class:`SessionSummary` (``--summary-json`` through ``to_dict()``) and
  :func:`format_summary`, the printed text.
"""

from teleop.session.launcher import STOP_TIMEOUT_S, SessionOptions, run_session
from teleop.session.monitor import Monitor
from teleop.session.summary import SessionSummary, format_summary

__all__ = ["STOP_TIMEOUT_S", "SessionOptions", "Monitor", "run_session", "SessionSummary", "format_summary"]
