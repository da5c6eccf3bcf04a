"""``python -m services.recorder`` (or ``keyservo run recorder``): record keyservo/<rig>/** to an MCAP file."""

import sys

from common.service import ServiceSpec, run_spec
from services.recorder.stage import RecorderSettings, RecorderStage

SPEC = ServiceSpec("recorder", "Record keyservo/<rig>/** to an MCAP file.", RecorderSettings, RecorderStage)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
