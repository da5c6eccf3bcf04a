"""Fault injection for ``keyservo check driver``: robot_sim's driver that accepts NaN velocities.

It decodes ``servo/command`` without the finite-value check and reads a NaN as zero (``np.nan_to_num``),
so a command with one NaN still drives the other joints; everything else is robot_sim's. Run as
``python -m tests.drivers.accepts_nan`` with robot_sim's options.
"""

import sys

import numpy as np

from common import keys
from common.messages import JointCommand, MessageError, decode_array, unpack
from common.service import Service, ServiceSpec, run_spec
from services.robot_sim.stage import RobotSimSettings, RobotSimStage


class LaxJointCommand:
    """A JointCommand decoder that lets NaN through, as zero."""

    @staticmethod
    def decode(payload: bytes) -> JointCommand:
        obj = unpack(payload)
        qdot = decode_array(obj.get("qdot"), "qdot", dtype="float64", shape=(None,))
        names = obj.get("names")
        if not isinstance(names, list) or len(names) != len(qdot):
            raise MessageError("names: one per velocity")
        return JointCommand(names=names, qdot=np.where(np.isnan(qdot), 0.0, qdot))


class AcceptsNanStage(RobotSimStage):
    def run(self, service: Service) -> None:
        service.subscribe(keys.SERVO_COMMAND, LaxJointCommand, self.on_command)
        service.run(tick=lambda: self.tick(service), period_s=1.0 / self.settings.state_hz)


SPEC = ServiceSpec("robot_sim", "robot_sim that reads NaN velocities as zero (a broken driver, for tests).",
                   RobotSimSettings, AcceptsNanStage)

if __name__ == "__main__":
    sys.exit(run_spec(SPEC))
