"""The data tools' error types: one base that ``keyservo datagen`` reports as a one-line error."""

from __future__ import annotations


class DatagenError(ValueError):
    """Bad datagen settings, an output folder made with other settings, or no valid state for a frame."""


class RemovalError(DatagenError):
    """A marker removal that cannot be loaded, fails, or returns something other than the image."""
