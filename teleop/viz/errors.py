"""The viewer's error: a meshcat server that cannot start, does not answer in time, or exited."""

from __future__ import annotations

from teleop.errors import TeleopError

__all__ = ["ViewerError"]


class ViewerError(TeleopError, RuntimeError):
    """The meshcat server cannot be started, did not answer in time, or exited."""
