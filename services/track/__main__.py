"""``python -m services.track`` (or ``keyservo run track``): filter keypoints over time."""

import sys

from common.service import ServiceSpec, run_spec
from services.track.stage import TrackServiceSettings, TrackStage

SPEC = ServiceSpec("track", "Filter keypoints over time (UKF per keypoint).", TrackServiceSettings, TrackStage,
                   per_rig=TrackStage.for_rig)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
