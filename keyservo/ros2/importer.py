"""``keyservo import rosbag BAG OUT.mcap --map TOPIC=KEY …``: a ROS 2 bag as a keyservo recording.

The recording holds what ``keyservo replay BAG --map …`` would publish (see :mod:`keyservo.ros2.bag_reader`),
each message at the time the bag recorded it, so that ``score``, ``report``, ``export foxglove`` and a replay
into the perception chain read it as they read a run. A bag written by ``keyservo export ros2`` needs no
``--map`` and gives back the recording it came from, run metadata included.

Exit status: 0 when at least one message was written; 1 when none converted; 2 for a bag or ``--map`` that
cannot be used (one line each).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.mcap_io import McapRecorder
from common.profiles import ProfileError
from common.settings import ArgumentParser
from keyservo.ros2.bag_reader import BagError, BagSettings, BagSource
from keyservo.ros2.maps import MapError, parse_map


@dataclass
class ImportResult:
    path: Path
    written: int
    lines: list[str]
    notes: list[str]


def import_rosbag(bag: str | os.PathLike[str], out: str | os.PathLike[str], settings: BagSettings) -> ImportResult:
    """Write the keyservo recording of ``bag`` to ``out`` (replaced when it exists)."""
    out_p = Path(out)
    if out_p.is_dir():
        raise BagError(f"OUT.mcap {out_p} is a folder; name the .mcap file to write")
    if not out_p.parent.is_dir():
        raise BagError(f"OUT.mcap {out_p}: folder {out_p.parent} does not exist; create it or pick another path")
    with BagSource(bag, settings) as source:
        if out_p.exists() and any(out_p.resolve() == p.resolve() for p in (source.path, *source.path.glob("*"))):
            raise BagError(f"OUT.mcap {out_p} is part of the bag; write the recording to another file")
        part = out_p.with_name(out_p.name + ".part")
        try:
            with McapRecorder(part, metadata=source.run_metadata) as rec:
                for m in source.messages():
                    rec.write(m.topic, m.payload, m.log_time_ns, m.publish_time_ns)
                written = rec.count
            if written:
                os.replace(part, out_p)
        finally:
            part.unlink(missing_ok=True)
        return ImportResult(out_p, written, source.topic_lines(), list(source.notes))


def add_bag_args(parser: ArgumentParser) -> None:
    """``--map``, ``--rig`` and ``--profile``: the options of :class:`BagSettings` (import and replay)."""
    g = parser.add_argument_group("ROS 2 bags")
    g.add_argument("--map", action="append", default=[], metavar="TOPIC=KEY",
                   help="a bag topic and the stream it becomes, e.g. /camera/color/image_raw=camera/image "
                        "(repeatable; a bag written by `keyservo export ros2` maps itself)")
    g.add_argument("--rig", default=keys.DEFAULT_RIG, help=f"the rig of the streams (default {keys.DEFAULT_RIG})")
    g.add_argument("--profile", default=None,
                   help="match a JointState's joints to this profile's by name (and name a Float64MultiArray "
                        "command's values by its active joints); default: keep the topic's joints")


def bag_settings(args) -> BagSettings:
    """:class:`BagSettings` from :func:`add_bag_args`' options (ValueError in one line)."""
    try:
        return BagSettings(maps=tuple(parse_map(m) for m in args.map), rig=args.rig, profile=args.profile)
    except (MapError, ProfileError) as exc:
        raise ValueError(str(exc)) from None
    except ValueError as exc:
        raise ValueError(f"--rig: {exc}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo import rosbag``."""
    prog = "keyservo import rosbag"
    ap = ArgumentParser(prog=prog, description="Convert a ROS 2 bag (MCAP or sqlite3) into a keyservo recording.")
    ap.add_argument("bag", metavar="BAG", help="a rosbag2 folder, or its .mcap or .db3 file")
    ap.add_argument("out", metavar="OUT.mcap", help="the recording to write (replaced if it exists)")
    add_bag_args(ap)
    args = ap.parse_args(argv)
    try:
        settings = bag_settings(args)
        res = import_rosbag(args.bag, args.out, settings)
    except (BagError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    for line in res.lines:
        print(line)
    for note in res.notes:
        print(f"note: {note}", file=sys.stderr)
    if not res.written:
        print(f"{prog}: no message of the mapped topics converted; nothing written (see the lines above)",
              file=sys.stderr)
        return 1
    print(f"{res.path}: {res.written} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
