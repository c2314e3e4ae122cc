"""Exceptions of :mod:`teleop` (all derive from :class:`cbr.errors.CbrError`)."""

from __future__ import annotations

from cbr.errors import CbrError

__all__ = ["TeleopError", "DecodeError", "TransportError", "ConfigError"]


class TeleopError(CbrError):
    """Base class of every error raised by :mod:`teleop`."""


class DecodeError(TeleopError, ValueError):
    """A payload was rejected; ``reason`` is one of :data:`teleop.messages.REASONS`."""

    def __init__(self, reason: str, detail: str):
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}")


class TransportError(TeleopError, RuntimeError):
    """A zenoh session could not be configured or opened."""


class ConfigError(TeleopError, ValueError):
    """A node option is invalid (bad endpoint, file, value)."""
