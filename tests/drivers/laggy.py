"""A laggy arm for tests: robot_sim with command latency and a first-order velocity lag.

A command received at t is applied from t + ``latency_s`` on; the joints' velocity reference then follows it
through a first-order lag, v ← v + (v_cmd − v)(1 − e^{−h/``lag_s``}) every ``lag_step_s`` (exact for a
piecewise-constant command), as a real arm's velocity loop does. The driver layer's watchdog sets v_cmd to
zero 0.25 s after the last command (the lag then brings the arm to rest). Run as
``python -m tests.drivers.laggy`` with robot_sim's options plus ``--latency-s``, ``--lag-s``: the arm is the
whole of this file, the driver layer does the rest.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.service import ServiceSpec, run_spec
from common.settings import SettingsError
from services.driver.arm import Reading
from services.robot_sim.arm import SimArm
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


@dataclass
class LaggySettings(RobotSimSettings):
    latency_s: float = 0.03
    lag_s: float = 0.06
    lag_step_s: float = 0.002

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (0 <= self.latency_s <= 1 and 0 < self.lag_s <= 1 and 0 < self.lag_step_s <= self.lag_s):
            raise SettingsError("--latency-s must be in [0, 1], --lag-s in (0, 1], --lag-step-s in (0, lag_s]")


class LaggyArm(SimArm):
    def __init__(self, sim, settings: LaggySettings) -> None:
        super().__init__(sim)
        self.s = settings
        n = len(self._active)
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._v_cmd, self._v = np.zeros(n), np.zeros(n)
        self._t_lag: float | None = None

    def send(self, qdot: np.ndarray) -> None:
        self._pending.append((time.monotonic() + self.s.latency_s, np.asarray(qdot, float).copy()))

    def read(self) -> Reading:
        t = time.monotonic()
        if self._t_lag is None:
            self._t_lag = t
        while self._t_lag + self.s.lag_step_s <= t:
            self._t_lag += self.s.lag_step_s
            while self._pending and self._pending[0][0] <= self._t_lag:
                self._v_cmd = self._pending.popleft()[1]
            self._v = self._v + (self._v_cmd - self._v) * (1.0 - math.exp(-self.s.lag_step_s / self.s.lag_s))
            self.sim.command(self._active, self._v, self._t_lag)
        return super().read()


class LaggyStage(RobotSimStage):
    def make_arm(self):
        return LaggyArm(self.sim, self.settings)


SPEC = ServiceSpec("robot_sim", "robot_sim with command latency and a first-order velocity lag (for tests).",
                   LaggySettings, LaggyStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
