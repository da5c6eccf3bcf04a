"""``python -m services.detect`` (or ``keyservo run detect``): detect keypoints in each image."""

import sys

from common.service import ServiceSpec, run_spec
from services.detect.stage import DetectSettings, DetectStage

SPEC = ServiceSpec("detect", "Detect keypoints in each image.", DetectSettings, DetectStage)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
