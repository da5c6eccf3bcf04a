"""robot_sim's position-servo mode: the simulated arm as a hobby servo that takes position targets.

Each active joint has its own position servo, modelled as a command latency and a first-order lag: a target sent
at t takes effect at t + ``latency_s``, and the joint then moves at ``(target − q)/lag_s`` rad/s (at most
``speed_max``), recomputed every ``step_s``; a joint reaches 63 % of a step in ``lag_s`` and 95 % in 3·``lag_s``.
The joint itself is :class:`ArmSim`'s velocity servo, so contacts, joint limits and the held inactive joints are
the velocity mode's. Without a new target the servo holds the last one indefinitely, as a hobby servo does.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from services.driver.arm import Reading
from services.driver.position import PositionArm
from services.robot_sim.sim import ArmSim


class SimPositionServo(PositionArm):
    def __init__(self, sim: ArmSim, *, lag_s: float, latency_s: float, speed_max: float,
                 step_s: float = 0.002) -> None:
        if not (0 < lag_s <= 1 and 0 <= latency_s <= 1 and speed_max > 0 and 0 < step_s <= lag_s):
            raise ValueError("position servo: need 0 < lag_s <= 1, 0 <= latency_s <= 1, speed_max > 0, "
                             "0 < step_s <= lag_s")
        self.sim = sim
        self.lag_s, self.latency_s, self.speed_max, self.step_s = lag_s, latency_s, speed_max, step_s
        self._names = list(sim.profile.active)
        self._index = np.array(sim.profile.active_index, np.intp)
        self._target = sim.q[self._index]
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._t: float | None = None

    def connect(self) -> None:
        self._run_to(time.monotonic())

    def read(self) -> Reading:
        self._run_to(time.monotonic())
        return Reading(self.sim.q, self.sim.qdot, arm_time_ns=round(self.sim.sim_time * 1e9))

    def send_position(self, q: np.ndarray) -> None:
        now = time.monotonic()
        self._run_to(now)
        self._pending.append((now + self.latency_s, np.asarray(q, float).copy()))

    def _run_to(self, t: float) -> None:
        if self._t is None:
            self._t = t
            self.sim.advance(t)
            return
        n = math.floor((t - self._t) / self.step_s)
        if n > round(0.5 / self.step_s):       # a stalled caller: skip what cannot be caught up
            self._t += (n - round(0.5 / self.step_s)) * self.step_s
            n = round(0.5 / self.step_s)
        for _ in range(n):
            self._t += self.step_s
            while self._pending and self._pending[0][0] <= self._t:
                self._target = self._pending.popleft()[1]
            self.sim.advance(self._t)
            v = np.clip((self._target - self.sim.q[self._index]) / self.lag_s, -self.speed_max, self.speed_max)
            self.sim.command(self._names, v, self._t)
