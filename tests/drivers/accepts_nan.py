"""Fault injection for ``keyservo check driver``: robot_sim's driver that accepts NaN velocities.

It reads a NaN as zero (``np.nan_to_num``) before the driver layer's checks, so a command with one NaN still
drives the other joints; everything else is robot_sim's. Run as ``python -m tests.drivers.accepts_nan`` with
robot_sim's options.
"""

import sys

import numpy as np

from common.messages import JointCommand
from common.service import ServiceSpec, run_spec
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


class AcceptsNanStage(RobotSimStage):
    def __init__(self, settings: RobotSimSettings) -> None:
        super().__init__(settings)
        check = self.layer.filter.check
        self.layer.filter.check = lambda cmd: check(JointCommand(
            seq=cmd.seq, stamps=cmd.stamps, names=cmd.names, qdot=np.where(np.isnan(cmd.qdot), 0.0, cmd.qdot)))


SPEC = ServiceSpec("robot_sim", "robot_sim that reads NaN velocities as zero (a broken driver, for tests).",
                   RobotSimSettings, AcceptsNanStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
