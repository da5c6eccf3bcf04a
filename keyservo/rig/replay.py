"""``keyservo replay IN.mcap|BAG``: republish a recording (or a ROS 2 bag) on keyservo keys with its timing.

Message i goes out at ``t_start + (log_time_i − log_time_0) / rate``. ``--keys GLOB`` selects
streams by their full key (``keyservo/*/camera/**``) or by the stream alone (``camera/image``).

A ROS 2 bag (rosbag2 folder, ``.mcap`` or ``.db3``) plays through ``--map TOPIC=KEY`` (see
:mod:`keyservo.ros2.bag_reader`): its images, joint states and commands become keyservo messages with the
header stamp as the capture stamp, timed by the bag's timestamps. With ``--loop``, each pass over a bag goes on
from the last (``seq`` and stamps shifted by one pass), so the perception chain sees one stream.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.mcap_io import RecordedMessage, read_messages
from common.settings import ArgumentParser
from common.zenoh_session import add_zenoh_args, open_session, settings_from_args


def full_glob(pattern: str | None) -> str | None:
    """``camera/image`` → ``keyservo/*/camera/image``; a full key glob is kept (Zenoh-style ``*``/``**``)."""
    if not pattern or pattern.startswith(keys.PREFIX + "/"):
        return pattern
    return f"{keys.PREFIX}/*/{pattern}"


@dataclass(frozen=True)
class ReplaySettings:
    """``rate``: playback speed factor; ``loop``: start over at the end; ``keys``: only keys matching this glob."""

    rate: float = 1.0
    loop: bool = False
    keys: str | None = None

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError("--rate must be positive (1 = recorded speed)")


def play(session, passes: Callable[[int], Iterable[RecordedMessage]], *, rate: float = 1.0, loop: bool = False,
         settle_s: float = 0.5) -> int:
    """Publish the records of ``passes(0)``, then (``loop``) ``passes(1)``, …; returns how many were sent."""
    publishers = {}
    sent = 0
    k = 0
    while True:
        t_wall0, t_log0 = None, None
        for m in passes(k):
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
        k += 1
        if not loop or sent == 0:
            return sent


def replay(session, path: Path, *, rate: float = 1.0, loop: bool = False, pattern: str | None = None,
           settle_s: float = 0.5) -> int:
    """Publish the selected messages of a keyservo recording; returns how many were sent."""
    return play(session, lambda _k: read_messages(path, topics=full_glob(pattern)), rate=rate, loop=loop,
                settle_s=settle_s)


def main(argv: list[str] | None = None) -> int:
    from keyservo.ros2.bag_reader import BagError, BagSource
    from keyservo.ros2.identify import ROS2, NotOursError, identify, require_recording
    from keyservo.ros2.importer import add_bag_args, bag_settings

    prog = "keyservo replay"
    parser = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("mcap", type=Path, metavar="IN.mcap|BAG")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true")
    parser.add_argument("--keys", default=None, metavar="GLOB", help="only keys matching GLOB, e.g. camera/image")
    add_bag_args(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    try:
        settings = ReplaySettings(rate=args.rate, loop=args.loop, keys=args.keys)
        bag = bag_settings(args)
        zsettings = settings_from_args(args)
    except ValueError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    source = None
    try:
        if identify(args.mcap).kind == ROS2:
            source = BagSource(args.mcap, bag)
        else:
            path = require_recording(args.mcap, prog, bag_ok=True)
            if bag.maps:
                parser.exit(2, f"{prog}: error: --map is for ROS 2 bags; {path} is a keyservo recording, which "
                               "plays on its own keys (select them with --keys)\n")
    except (NotOursError, BagError) as exc:
        parser.exit(2, f"{prog}: {exc}\n")
    glob = full_glob(settings.keys)
    if source is not None and glob is not None and not source.keys_matching(glob):
        source.close()
        parser.exit(2, f"{prog}: error: --keys {settings.keys} matches none of the mapped keys "
                       f"({', '.join(source.keys_matching(None))}); change --keys or --map\n")
    if source is None:
        passes = lambda _k: read_messages(path, topics=glob)  # noqa: E731
    else:
        passes = lambda k: source.messages(keys_glob=glob, loop=k)  # noqa: E731
    try:
        with open_session(zsettings) as session:
            n = play(session, passes, rate=settings.rate, loop=settings.loop)
    except KeyboardInterrupt:                  # the way a --loop ends
        print(f"{prog}: stopped", file=sys.stderr)
        return 130
    finally:
        if source is not None:
            source.close()
    if source is not None:
        for line in source.topic_lines():
            print(line)
        for note in source.notes:
            print(f"note: {note}", file=sys.stderr)
    print(f"replayed {n} messages from {args.mcap}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
