"""A laggy arm for tests: robot_sim's driver with command latency and a first-order velocity lag.

A command received at t is applied from t + ``latency_s`` on; the joints' velocity reference then follows it
through a first-order lag, v ← v + (v_cmd − v)(1 − e^{−h/``lag_s``}) every ``lag_step_s`` (exact for a
piecewise-constant command), as a real arm's velocity loop does. The watchdog sets v_cmd to zero
``watchdog_s`` after the last command received (the lag then brings the arm to rest). Run as
``python -m tests.drivers.laggy`` with robot_sim's options plus ``--latency-s``, ``--lag-s``.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.messages import JointCommand, MessageError
from common.service import Service, ServiceSpec, run_spec
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


@dataclass
class LaggySettings(RobotSimSettings):
    latency_s: float = 0.03
    lag_s: float = 0.06
    lag_step_s: float = 0.002

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (0 <= self.latency_s <= 1 and 0 < self.lag_s <= 1 and 0 < self.lag_step_s <= self.lag_s):
            raise ValueError("--latency-s must be in [0, 1], --lag-s in (0, 1], --lag-step-s in (0, lag_s]")


class LaggyStage(RobotSimStage):
    def __init__(self, settings: LaggySettings) -> None:
        super().__init__(settings)
        n = len(self.profile.active)
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._v_cmd, self._v = np.zeros(n), np.zeros(n)
        self._t_last_cmd = -math.inf
        self._t_lag: float | None = None

    def on_command(self, cmd: JointCommand) -> None:
        active = list(self.profile.active)
        if len(set(cmd.names)) != len(cmd.names) or any(n not in active for n in cmd.names):
            raise MessageError(f"cannot drive {cmd.names}; profile {self.profile.name} drives {active}")
        v = np.zeros(len(active))
        v[[active.index(n) for n in cmd.names]] = np.clip(cmd.qdot, -self.sim.qdot_max, self.sim.qdot_max)
        now = time.monotonic()
        self._t_last_cmd = now
        self._pending.append((now + self.settings.latency_s, v))

    def _lag_to(self, t: float) -> None:
        s = self.settings
        if self._t_lag is None:
            self._t_lag = t
        while self._t_lag + s.lag_step_s <= t:
            self._t_lag += s.lag_step_s
            while self._pending and self._pending[0][0] <= self._t_lag:
                self._v_cmd = self._pending.popleft()[1]
            if self._t_lag - self._t_last_cmd > s.watchdog_s:
                self._v_cmd = np.zeros_like(self._v_cmd)
            self._v = self._v + (self._v_cmd - self._v) * (1.0 - math.exp(-s.lag_step_s / s.lag_s))
            self.sim.command(list(self.profile.active), self._v, self._t_lag)

    def tick(self, service: Service) -> None:
        self._lag_to(time.monotonic())
        super().tick(service)


SPEC = ServiceSpec("robot_sim", "robot_sim with command latency and a first-order velocity lag (for tests).",
                   LaggySettings, LaggyStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
