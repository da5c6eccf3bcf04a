"""``keyservo replay IN.mcap``: republish a recording on its own keys with the recorded timing.

Message i goes out at ``t_start + (log_time_i − log_time_0) / rate``. ``--keys GLOB`` selects
streams by their full key (``keyservo/*/camera/**``) or by the stream alone (``camera/image``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from common import keys
from common.mcap_io import read_messages
from common.settings import ArgumentParser
from common.zenoh_session import add_zenoh_args, open_session, settings_from_args


def full_glob(pattern: str | None) -> str | None:
    """``camera/image`` → ``keyservo/*/camera/image``; a full key glob is kept (Zenoh-style ``*``/``**``)."""
    if not pattern or pattern.startswith(keys.PREFIX + "/"):
        return pattern
    return f"{keys.PREFIX}/*/{pattern}"


def replay(session, path: Path, *, rate: float = 1.0, loop: bool = False, pattern: str | None = None,
           settle_s: float = 0.5) -> int:
    """Publish the selected messages; returns how many were sent."""
    publishers = {}
    sent = 0
    while True:
        t_wall0, t_log0 = None, None
        for m in read_messages(path, topics=full_glob(pattern)):
            if m.topic not in publishers:
                publishers[m.topic] = session.declare_publisher(m.topic)
                if t_wall0 is None:
                    time.sleep(settle_s)
            if t_wall0 is None:
                t_wall0, t_log0 = time.monotonic(), m.log_time_ns
            delay = t_wall0 + (m.log_time_ns - t_log0) / 1e9 / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publishers[m.topic].put(m.payload)
            sent += 1
        if not loop or sent == 0:
            return sent


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="keyservo replay", description=__doc__.splitlines()[0])
    parser.add_argument("mcap", type=Path, metavar="IN.mcap")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true")
    parser.add_argument("--keys", default=None, metavar="GLOB", help="only keys matching GLOB, e.g. camera/image")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if not args.mcap.is_file():
        parser.exit(2, f"keyservo replay: error: {args.mcap}: no such file\n")
    if args.rate <= 0:
        parser.exit(2, "keyservo replay: error: --rate must be positive (1 = recorded speed)\n")
    try:
        zsettings = settings_from_args(args)
    except ValueError as exc:
        parser.exit(2, f"keyservo replay: error: {exc}\n")
    with open_session(zsettings) as session:
        n = replay(session, args.mcap, rate=args.rate, loop=args.loop, pattern=args.keys)
    print(f"replayed {n} messages from {args.mcap}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
