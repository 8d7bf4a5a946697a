"""Errors raised by the drivers.

``drivers`` may not import ``runtime``, so it has its own small tree; every
leaf also subclasses the matching stdlib exception (the python-can habit), so
the daemon can catch ``ValueError`` for configuration problems and
``ConnectionError`` for transports that cannot be opened.
"""

from __future__ import annotations

__all__ = ["DriverError", "DriverConfigError", "EncodeError", "TransportError"]


class DriverError(Exception):
    """Base of every error the drivers raise on purpose."""


class DriverConfigError(DriverError, ValueError):
    """A driver configuration value is missing or wrong; the message names the key."""


class EncodeError(DriverError, ValueError):
    """A value handed to an encoder cannot be put on the wire (non-finite,
    outside the protocol range, wrong shape). Decoders never raise: they
    return a :class:`drivers.messages.DropReason` instead."""


class TransportError(DriverError, ConnectionError):
    """A server or bus could not be started (address in use, no such device)."""
