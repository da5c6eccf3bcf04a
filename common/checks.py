"""Checks that the services' settings share: finite numbers and a positive time step."""

from __future__ import annotations

import numpy as np

from common.settings import SettingsError


class InvalidTimestep(SettingsError):
    """Δt is not a positive finite number."""


def finite_number(v: object) -> bool:
    """A real, finite int or float (numpy scalars included); ``bool`` is not a number here."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
        and bool(np.isfinite(v))  # type: ignore[arg-type]


def positive_number(v: object) -> bool:
    return finite_number(v) and float(v) > 0  # type: ignore[arg-type]


def check_timestep(dt: object) -> None:
    """Raise :class:`InvalidTimestep` unless ``dt`` is a positive finite number of seconds."""
    if not positive_number(dt):
        raise InvalidTimestep(f"dt {dt!r} must be a positive number of seconds (1 / loop rate)")
