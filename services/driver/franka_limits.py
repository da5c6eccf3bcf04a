"""Franka's published joint limits, per joint 1..7, and the share of them the franky driver uses.

Sources: Franka's "Robot and interface specifications" (the Franka Control Interface documentation, page
``control_parameters``), which libfranka also carries as ``kMaxJointVelocity``, ``kMaxJointAcceleration`` and
``kMaxJointJerk`` in ``include/franka/rate_limiting.h``; franky starts with the same values
(``Robot.joint_velocity_limit.max`` and its acceleration and jerk siblings).

* Franka Emika Robot (Panda): q̇ 2.175 (joints 1-4), 2.61 (5-7) rad/s; q̈ 15, 7.5, 10, 12.5, 15, 20, 20 rad/s²;
  q⃛ 7500, 3750, 5000, 6250, 7500, 10000, 10000 rad/s³.
* Franka Research 3: q̇ 2.62 (1-4), 5.26, 4.18, 5.26 rad/s (the FR3 also lowers its velocity limits near the
  ends of each joint's range); q̈ 10 rad/s² and q⃛ 5000 rad/s³ on every joint.

:data:`FRANKA` is the smaller of the two on every joint, so a driver within it is within both arms' limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    velocity: tuple[float, ...]        # rad/s
    acceleration: tuple[float, ...]    # rad/s²
    jerk: tuple[float, ...]            # rad/s³

    def scaled(self, velocity: float, dynamics: float) -> JointLimits:
        """These limits with the velocity capped at ``velocity`` and acceleration and jerk times ``dynamics``."""
        return JointLimits(tuple(float(v) for v in np.minimum(self.velocity, velocity)),
                           tuple(dynamics * a for a in self.acceleration), tuple(dynamics * j for j in self.jerk))


PANDA = JointLimits(velocity=(2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61),
                    acceleration=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
                    jerk=(7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0))
FR3 = JointLimits(velocity=(2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26),
                  acceleration=(10.0,) * 7, jerk=(5000.0,) * 7)
FRANKA = JointLimits(*(tuple(float(x) for x in np.minimum(a, b)) for a, b in
                       ((PANDA.velocity, FR3.velocity), (PANDA.acceleration, FR3.acceleration),
                        (PANDA.jerk, FR3.jerk))))


def stop_time(v: np.ndarray, acceleration: np.ndarray, jerk: np.ndarray) -> float:
    """Seconds a jerk-limited stop from ``v`` takes at most, per joint ``|v|/a + a/j`` (exact when the stop
    reaches full deceleration, an upper bound otherwise); the slowest joint's."""
    v, a, j = np.abs(np.asarray(v, float)), np.asarray(acceleration, float), np.asarray(jerk, float)
    t = np.where(v > 0, v / a + a / j, 0.0)
    return float(t.max()) if t.size else 0.0
