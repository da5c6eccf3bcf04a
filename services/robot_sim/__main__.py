"""``python -m services.robot_sim`` (or ``keyservo run robot_sim``): muJoCo arm driven by joint-velocity commands."""

import sys

from common.service import ServiceSpec, run_spec
from services.robot_sim.stage import RobotSimSettings, RobotSimStage

SPEC = ServiceSpec("robot_sim", "MuJoCo arm driven by joint-velocity commands.", RobotSimSettings, RobotSimStage)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
