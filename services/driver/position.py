"""Arms that take position targets, not velocities (hobby servos such as the SO-101's): the driver layer's
position interface.

A :class:`PositionArm` is told where each active joint should be. :class:`PositionDriven` makes one an
:class:`~services.driver.arm.Arm`, so the driver layer drives it like any other: it integrates the servo's
joint velocities into position targets, ``target ← target + q̇·Δt`` on every reading (the layer reads at
``state_hz``) and on every new command, and sends them. The target starts at the measured position, never
leaves the joint range it is given, and is kept within ``max_lead`` (rad) of the measured position, so a joint
that is blocked meets a bounded push, not a growing one.

To stop (a zero command, the watchdog, a fault, the exit) it sends the position the joint will have reached when
the target takes effect, ``q + q̇·latency_s`` from the last reading: the target a servo with that much command
latency can hold without running past it or pulling back. :meth:`PositionDriven.stop_time` tells the layer's
watchdog that the arm needs ``latency_s`` plus ``settle_s`` (its servos' own settling) and one reading to come to
rest, so the watchdog's zero comes early enough for the arm to be at rest ``rest_by_s`` after the last command.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from services.driver.arm import Arm, Reading


class PositionArm(ABC):
    """An arm driven by position targets for its active joints; every method runs on the layer's thread."""

    @abstractmethod
    def connect(self) -> None:
        """Open the link (or raise ArmDisconnected)."""

    def start_home(self, q: np.ndarray) -> None:
        """Begin moving every joint to ``q``; the default does nothing (the arm starts there)."""
        return None

    def homing(self) -> bool:
        return False

    @abstractmethod
    def read(self) -> Reading:
        """The measured state of every profile joint."""

    @abstractmethod
    def send_position(self, q: np.ndarray) -> None:
        """Hold the active joints at ``q`` (rad, profile order of the active joints) until the next call."""

    def recover(self) -> None:
        """Clear a fault (raise ArmFault if the arm cannot)."""
        return None

    def close(self) -> None:
        """Release the link."""
        return None


class PositionDriven(Arm):
    """The velocity :class:`Arm` the layer drives, made of a :class:`PositionArm` (see the module docstring).

    ``active``: the indices of the active joints among the profile's joints; ``lo``/``hi``: their ranges (rad);
    ``clock``: monotonic seconds (tests pass their own).
    """

    def __init__(self, arm: PositionArm, active: np.ndarray | list[int], lo: np.ndarray, hi: np.ndarray, *,
                 max_lead: float = 0.2, latency_s: float = 0.0, settle_s: float = 0.0, period_s: float = 0.01,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.arm = arm
        self._active = np.asarray(active, np.intp)
        self._lo, self._hi = np.asarray(lo, float), np.asarray(hi, float)
        self.max_lead, self.latency_s, self.period_s = float(max_lead), float(latency_s), float(period_s)
        self.settle_s = float(settle_s)
        self._clock = clock
        self._v = np.zeros(len(self._active))
        self._target: np.ndarray | None = None
        self._t: float | None = None
        self._last: Reading | None = None

    @property
    def target(self) -> np.ndarray | None:
        """The position target sent last (active joints), or None before the first reading."""
        return None if self._target is None else self._target.copy()

    # ---- the Arm interface
    def connect(self) -> None:
        self._target, self._t, self._last = None, None, None
        self._v = np.zeros_like(self._v)
        self.arm.connect()

    def start_home(self, q: np.ndarray) -> None:
        self._target = None
        self.arm.start_home(q)

    def homing(self) -> bool:
        return self.arm.homing()

    def read(self) -> Reading:
        reading = self.arm.read()
        self._last = reading
        if not self.arm.homing():
            self._advance(reading)
        return reading

    def send(self, qdot: np.ndarray) -> None:
        if self._last is not None and self._target is not None:
            self._advance(self._last)                # the old velocity up to now
        v = np.asarray(qdot, float)
        if not v.any():
            self._v = np.zeros_like(self._v)
            self._hold()
            return
        self._v = v.copy()

    def stop(self) -> None:
        self._v = np.zeros_like(self._v)
        self._hold()

    def recover(self) -> None:
        self.arm.recover()

    def close(self) -> None:
        self.arm.close()

    def stop_time(self, qdot: np.ndarray) -> float:
        return self.latency_s + self.settle_s + self.period_s if np.asarray(qdot).any() else 0.0

    # ---- internals
    def _advance(self, reading: Reading) -> None:
        now = self._clock()
        q = reading.q[self._active]
        if self._target is None:
            self._target, self._t = q.copy(), now
            self.arm.send_position(self._target)
            return
        dt = max(0.0, now - self._t)
        self._t = now
        if not self._v.any():
            return
        target = np.clip(self._target + self._v * dt, self._lo, self._hi)
        self._target = np.clip(target, q - self.max_lead, q + self.max_lead)
        self.arm.send_position(self._target)

    def _hold(self) -> None:
        """Stop where the joints will be when the target takes effect."""
        if self._last is None:
            return
        q = self._last.q[self._active] + self._last.qdot[self._active] * self.latency_s
        self._target = np.clip(q, self._lo, self._hi)
        self._t = self._clock()
        self.arm.send_position(self._target)
