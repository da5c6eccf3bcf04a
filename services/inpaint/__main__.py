"""``python -m services.inpaint`` (or ``keyservo run inpaint``): remove occlusions before detection."""

import sys

from common.service import ServiceSpec, run_spec
from services.inpaint.stage import InpaintSettings, InpaintStage


def start(settings: InpaintSettings) -> InpaintStage:
    """Set the process's torch and OpenCV threads (process-wide, so once, here: torch ``--threads`` when given,
    else 1; OpenCV 1), then build the stage."""
    if settings.backend == "net":
        from common.inference import network_threads, set_process_threads

        set_process_threads(network_threads(settings.threads, "torch"))
    return InpaintStage(settings)


SPEC = ServiceSpec("inpaint", "Remove occlusions before detection.", InpaintSettings, start,
                   per_rig=InpaintStage.for_rig)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
