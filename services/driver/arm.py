"""What a driver implements: the arm behind the driver layer (``services.driver.layer``).

An :class:`Arm` takes joint velocities for the profile's active joints and reports the measured state of every
joint the profile names. It knows nothing about Zenoh, commands that are not valid, the watchdog or the
status key: the layer does all that, and calls the arm only with finite velocities within the limit.

Errors are of two kinds. :class:`ArmFault` is a fault the arm reports while connected (a reflex, a motion
aborted): the layer stops the arm, calls :meth:`Arm.recover` and holds until the next valid command.
:class:`ArmDisconnected` means the link to the arm is gone: the layer calls :meth:`Arm.close`, then
:meth:`Arm.connect` again with a bounded back-off.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


class ArmFault(RuntimeError):
    """The arm reports a fault it may recover from (a reflex, an aborted motion); the message says which."""


class ArmDisconnected(ArmFault):
    """The link to the arm is lost (or cannot be made): the layer reconnects."""


@dataclass(frozen=True)
class Reading:
    """The arm's measured state of every profile joint, in the profile's order: q (rad), qdot (rad/s).

    ``fresh`` is False when the arm has sent nothing new since the last reading (the layer publishes only
    fresh ones: a state is stamped when it arrives, not re-stamped). ``arm_time_ns`` is the arm's own clock
    when it measured the state (ns, any epoch), for an arm that reports one: the intervals between states
    then come from the arm, not from when each reading happened to arrive.
    """

    q: np.ndarray
    qdot: np.ndarray
    fresh: bool = True
    arm_time_ns: int | None = None


class Arm(ABC):
    """One arm, as the driver layer sees it. Every method runs on the layer's one thread."""

    @abstractmethod
    def connect(self) -> None:
        """Open the link to the arm (or raise :class:`ArmDisconnected`). Called again after a lost link."""

    def start_home(self, q: np.ndarray) -> None:
        """Begin a position motion of every joint to ``q`` (the profile's order); :meth:`homing` reports progress.

        The default does nothing: an arm that starts where the rig expects it (a simulator) needs no motion.
        """
        return None

    def homing(self) -> bool:
        """Whether the motion of :meth:`start_home` is still under way (it raises ArmFault if it failed)."""
        return False

    @abstractmethod
    def read(self) -> Reading:
        """The newest measured state (raises ArmFault or ArmDisconnected)."""

    @abstractmethod
    def send(self, qdot: np.ndarray) -> None:
        """Move the active joints at ``qdot`` (rad/s, one finite value per active joint, within the limit), until
        the next call; the other joints hold their home position."""

    @abstractmethod
    def stop(self) -> None:
        """Bring every joint to rest as fast as the arm's limits allow (it must not raise ArmFault for a fault it
        already reported)."""

    def recover(self) -> None:
        """Clear a fault after :meth:`stop` (raise ArmFault if the arm cannot); the default has nothing to clear."""
        return None

    def close(self) -> None:
        """Release the link to the arm (the layer has stopped the arm, or the link is already gone)."""
        return None

    def stop_time(self, qdot: np.ndarray) -> float:
        """Seconds the arm takes to come to rest from ``qdot`` (active joints) once told to stop; 0 for an arm that
        stops at once. The layer's watchdog starts the stop this much earlier than it otherwise would."""
        return 0.0
