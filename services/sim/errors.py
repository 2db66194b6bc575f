"""Named errors of the simulator. Each carries the offending input and the reason."""

from __future__ import annotations


class SimError(Exception):
    """Base class of every error the simulator raises on bad input."""


class SimConfigError(SimError, ValueError):
    """A configuration value cannot make a field (``field`` names it)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"sim config {field}: {reason}")
        self.field = field
        self.reason = reason


class RayInputError(SimError, ValueError):
    """Ray directions or times handed to the caster are unusable (wrong shape, NaN, zero length)."""

    def __init__(self, what: str, reason: str) -> None:
        super().__init__(f"ray input {what}: {reason}")
        self.what = what
        self.reason = reason


class TargetFileError(SimError, ValueError):
    """The ranging-target CSV cannot be read (``path`` names it)."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"ranging targets {path}: {reason}")
        self.path = path
        self.reason = reason
