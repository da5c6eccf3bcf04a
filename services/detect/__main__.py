"""``python -m services.detect`` (or ``keyservo run detect``): detect keypoints in each image, answer goal images."""

import sys

from common.service import ServiceSpec, run_spec
from services.detect.stage import DetectSettings, DetectStage


def start(settings: DetectSettings) -> DetectStage:
    """Set the process's torch and OpenCV threads (process-wide, so once, here: torch ``--threads`` when given,
    else 1; OpenCV 1), then build the stage."""
    if settings.backend != "aruco":
        from common.inference import network_threads, set_process_threads

        set_process_threads(network_threads(settings.threads, "torch"))
    return DetectStage(settings)


SPEC = ServiceSpec("detect", "Detect keypoints in each image; answer each goal/image on servo/goal.", DetectSettings,
                   start, per_rig=DetectStage.for_rig)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
