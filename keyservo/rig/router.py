"""``keyservo router``: a Zenoh router process (there is no zenohd on PyPI or apt).

Services and tools on other machines join it with ``--connect tcp/HOST:7447``. It takes the shared
Zenoh options (``--listen``, ``--connect``, ``--zenoh-config``, ``--scout``); its mode is always
``router``.
"""

from __future__ import annotations

import signal
import sys
import threading
from dataclasses import replace

from common.settings import ArgumentParser
from common.zenoh_session import ZenohSettings, add_zenoh_args, open_session, settings_from_args

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def serve(zs: ZenohSettings, stop: threading.Event) -> None:
    """Hold a router session open on ``zs`` until ``stop`` is set."""
    with open_session(zs):
        print(f"zenoh router listening on {', '.join(zs.listen)}", flush=True)
        while not stop.wait(0.5):
            pass


def settings_from_argv(parser: ArgumentParser, argv: list[str] | None) -> ZenohSettings:
    add_zenoh_args(parser)
    parser.set_defaults(mode="router")
    args = parser.parse_args(argv)
    if args.mode != "router":
        parser.exit(2, f"{parser.prog}: error: --mode {args.mode}: a router runs in router mode; drop --mode\n")
    try:
        zs = settings_from_args(args)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    return zs if zs.listen else replace(zs, listen=(DEFAULT_LISTEN,))


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="keyservo router", description=__doc__.splitlines()[0])
    zs = settings_from_argv(parser, argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    serve(zs, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
