"""``python -m services.camera`` (or ``keyservo run camera``): publish camera images (sim render or a video source)."""

import sys

from common.service import ServiceSpec, run_spec
from services.camera.stage import CameraSettings, make_camera

SPEC = ServiceSpec("camera", "Publish camera images (sim render or a video source).", CameraSettings, make_camera)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
