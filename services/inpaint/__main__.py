"""``python -m services.inpaint`` (or ``keyservo run inpaint``): remove occlusions before detection."""

import sys

from common.service import ServiceSpec, run_spec
from services.inpaint.stage import InpaintSettings, InpaintStage

SPEC = ServiceSpec("inpaint", "Remove occlusions before detection.", InpaintSettings, InpaintStage)


def main(argv: list[str] | None = None) -> int:
    return run_spec(SPEC, argv)


if __name__ == "__main__":
    sys.exit(main())
