"""The simulated arm as the driver layer sees it: :class:`ArmSim`'s velocity servo behind the :class:`Arm` interface.

The simulation keeps wall time: every reading and command first runs the physics up to ``time.monotonic()``.
The arm starts where the rig expects it (the profile's home, or ``q0``), so it needs no motion to get there, and
it stops within a physics step or two (``stop_time`` 0).
"""

from __future__ import annotations

import time

import numpy as np

from services.driver.arm import Arm, Reading
from services.robot_sim.sim import ArmSim


class SimArm(Arm):
    def __init__(self, sim: ArmSim) -> None:
        self.sim = sim
        self._active = list(sim.profile.active)

    def connect(self) -> None:
        self.sim.advance(time.monotonic())

    def read(self) -> Reading:
        self.sim.advance(time.monotonic())
        return Reading(self.sim.q, self.sim.qdot, arm_time_ns=round(self.sim.sim_time * 1e9))

    def send(self, qdot: np.ndarray) -> None:
        self.sim.command(self._active, qdot, time.monotonic())

    def stop(self) -> None:
        self.send(np.zeros(len(self._active)))
