"""``keyservo arm check RIG.toml``: a rig file read by the loader, then tried in the scene the services build.

It says in one line, with exit status 2, what is wrong with a rig that cannot work: a file the loader refuses
(a missing field, a joint or body its MJCF lacks, an MJCF that does not load), a camera that sees none of the
arm at home, or a keypoint that is never visible over the goal box (:func:`keyservo.arm.add.check_rig`).
Otherwise it prints the check's findings.
"""

from __future__ import annotations

import sys

from common.profiles import get_profile
from common.settings import ArgumentParser, settings_errors


def main(argv: list[str] | None = None) -> int:
    from .add import check_rig

    parser = ArgumentParser(prog="keyservo arm check", description="a rig file in the scene the services build")
    parser.add_argument("rig", metavar="RIG", help="a rig file's path or a built-in profile's name")
    args = parser.parse_args(argv)
    with settings_errors(parser.prog):
        for line in check_rig(get_profile(args.rig))["lines"]:
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
