"""Fault injection for ``keyservo check driver``: robot_sim's driver with its watchdog taken out.

The arm keeps the last commanded velocity however long the commands stop (a 1e9 s watchdog, in the physics and
in the driver layer); everything else is robot_sim's. Run as ``python -m tests.drivers.no_watchdog`` with
robot_sim's options.
"""

import dataclasses
import sys

from common.service import ServiceSpec, run_spec
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


class NoWatchdogStage(RobotSimStage):
    def __init__(self, settings: RobotSimSettings) -> None:
        super().__init__(dataclasses.replace(settings, watchdog_s=1e9, rest_by_s=1e9))


SPEC = ServiceSpec("robot_sim", "robot_sim without a watchdog (a broken driver, for tests).", RobotSimSettings,
                   NoWatchdogStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
