"""``keyservo check WHAT``: conformance checks. ``driver``: the contract an arm driver must keep."""

from __future__ import annotations

import importlib
import sys

CHECKS = {"driver": "keyservo.deploy.driver_check"}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    what = argv[0] if argv else ""
    if what not in CHECKS:
        print(f"keyservo check: error: name what to check: {', '.join(CHECKS)} "
              "(for example: keyservo check driver --profile panda-3j5kp --connect tcp/127.0.0.1:7447)",
              file=sys.stderr)
        return 2
    return importlib.import_module(CHECKS[what]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
