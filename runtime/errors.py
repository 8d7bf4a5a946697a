"""The one exception tree of edgecomp.

Leaves also subclass the matching stdlib exception, so callers that catch
``ValueError`` keep working (the python-can habit).
"""

from __future__ import annotations

__all__ = ["EdgecompError", "InputError", "ModelError", "MissingExtraError"]


class EdgecompError(Exception):
    """Base of every error edgecomp raises on purpose."""


class InputError(EdgecompError, ValueError):
    """A file or value given by the user cannot be used. The message names
    the file, line and column (or key) and says what was wrong. The command
    line turns it into exit status 2."""


class ModelError(EdgecompError, ValueError):
    """A compensator model that cannot be used (corrupt, other robot, failed self-test)."""


class MissingExtraError(EdgecompError, ImportError):
    """A command needs an optional dependency group that is not installed."""
