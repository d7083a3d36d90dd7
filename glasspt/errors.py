"""Errors that glasspt reports to users as one line (the CLI prints them without a traceback)."""

from __future__ import annotations


class GlassptError(Exception):
    """Base class of every error glasspt reports to a user."""


class SceneError(GlassptError):
    """A scene file is malformed: names the file and the dotted field, e.g.

    ``scenes/room.toml: materials.glass.ior: must be > 0 (got -1.0)``
    """

    def __init__(self, file: str, field: str, message: str):
        self.file = str(file)
        self.field = field
        self.message = message
        where = f"{self.file}: {field}" if field else self.file
        super().__init__(f"{where}: {message}")


class ImageError(GlassptError):
    """An image file (a render, a fit's target or mask) is unreadable, corrupt, of an unsupported
    format, or does not match the scene."""

    def __init__(self, file: str, message: str):
        self.file = str(file)
        self.message = message
        super().__init__(f"{self.file}: {message}")


class UsageError(GlassptError):
    """A bad argument to the CLI or the Python API (unknown parameter name, bad value)."""
