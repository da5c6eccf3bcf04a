"""Fault injection for ``keyservo check driver``: robot_sim whose motion to its start pose takes ``--home-s``
seconds (30 by default), so that it publishes ``robot/state`` but says ``hold`` on ``robot/status`` meanwhile,
as a real arm's driver does while it homes. Run as ``python -m tests.drivers.slow_home`` with robot_sim's
options.
"""

import sys
import time
from dataclasses import dataclass

from common.service import ServiceSpec, run_spec
from services.robot_sim.arm import SimArm
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


@dataclass
class SlowHomeSettings(RobotSimSettings):
    home_s: float = 30.0


class SlowHomeArm(SimArm):
    def __init__(self, sim, home_s: float) -> None:
        super().__init__(sim)
        self.home_s, self._until = home_s, 0.0

    def start_home(self, q) -> None:
        self._until = time.monotonic() + self.home_s

    def homing(self) -> bool:
        return time.monotonic() < self._until


class SlowHomeStage(RobotSimStage):
    def make_arm(self):
        return SlowHomeArm(self.sim, self.settings.home_s)


SPEC = ServiceSpec("robot_sim", "robot_sim that takes --home-s to reach its start pose (for tests).",
                   SlowHomeSettings, SlowHomeStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
