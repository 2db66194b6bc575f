"""Named errors of the calibration tools. Each carries the input it is about and the reason.

They derive from :class:`services.fusion.calib_io.CalibrationError` so a caller that reads and
writes calibration files handles one family of errors.
"""

from __future__ import annotations

from services.fusion.calib_io import CalibrationError

__all__ = [
    "CalibInputError",
    "CalibrationError",
    "EdgeExtractionError",
    "InitialGuessError",
    "NoUsableViews",
    "PcdError",
]


class CalibInputError(CalibrationError):
    """An input file or folder is missing, unreadable or of the wrong kind."""


class NoUsableViews(CalibrationError):
    """Intrinsic calibration has too few accepted chessboard views; ``rejected`` maps view -> reason."""

    def __init__(self, source: str, reason: str, rejected: dict[str, str] | None = None):
        self.rejected = dict(rejected or {})
        super().__init__(source, reason)


class PcdError(CalibrationError):
    """A PCD file that our reader cannot use (bad header, unsupported layout, truncated data)."""


class InitialGuessError(CalibrationError):
    """The initial extrinsic cannot start the optimisation (singular, or the cloud misses the image)."""


class EdgeExtractionError(CalibrationError):
    """Too few 3D or image edges to align (an empty cloud, a featureless image)."""
