"""``python -m services.servo`` (or ``keyservo run servo``): adaptive image-based visual servoing."""

import sys

from common.service import ServiceSpec, run_spec
from services.servo.stage import ServoServiceSettings, ServoStage

SPEC = ServiceSpec("servo", "Adaptive image-based visual servoing.", ServoServiceSettings, ServoStage)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
