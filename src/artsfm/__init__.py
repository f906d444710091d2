"""artsfm: articulated structure-from-motion from one calibrated camera."""

__version__ = "0.1.0"
