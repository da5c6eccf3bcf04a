"""``keyservo inspect FILE``: what a file holds, and how this project reads it.

* a keyservo recording (or a run directory): its profile, rig, detector, streams with their message counts,
  duration and frame size;
* a ROS 2 bag (folder, ``.mcap`` or ``.db3``): storage, duration, each topic's type and count (an image
  topic's encoding and size too), and the ``--map`` that would feed its images and joint states to a rig, as a
  ready ``keyservo import rosbag`` line;
* an MCAP of another encoding: its channels;
* anything else: one line saying what it is, and exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from mcap.reader import make_reader

from common import keys
from common import messages as msg
from common.mcap_io import read_messages, read_metadata
from common.settings import ArgumentParser
from keyservo.ros2 import from_ros, msgs
from keyservo.ros2.bag_reader import store_for
from keyservo.ros2.identify import (
    KEYSERVO,
    OTHER_MCAP,
    RECOVER,
    ROS2,
    FileInfo,
    NotOursError,
    identify,
    require_recording,
)
from keyservo.ros2.maps import IMAGE_TYPES


def describe_recording(info: FileInfo) -> list[str]:
    """Lines about a keyservo recording."""
    path = info.path
    meta = read_metadata(path)
    counts: dict[str, int] = {}
    t0 = t1 = None
    summary = None
    if info.finished:
        with open(path, "rb") as fh:
            try:
                summary = make_reader(fh).get_summary()
            except Exception:  # noqa: BLE001 - fall back to reading every message
                summary = None
    if summary is not None and summary.statistics is not None:
        st = summary.statistics
        for cid, n in st.channel_message_counts.items():
            topic = summary.channels[cid].topic
            counts[topic] = counts.get(topic, 0) + n
        if st.message_count:
            t0, t1 = st.message_start_time, st.message_end_time
    else:
        for rec in read_messages(path):
            counts[rec.topic] = counts.get(rec.topic, 0) + 1
            t0 = rec.log_time_ns if t0 is None else min(t0, rec.log_time_ns)
            t1 = rec.log_time_ns if t1 is None else max(t1, rec.log_time_ns)
    size = ""
    for rec in read_messages(path, topics=f"{keys.PREFIX}/*/{keys.CAMERA_IMAGE}"):
        try:
            h, w = msg.Frame.decode(rec.payload).image.shape[:2]
            size = f" ({w}x{h})"
        except msg.MessageError:
            continue
        break
    frames = sum(n for t, n in counts.items() if t.endswith("/" + keys.CAMERA_IMAGE))
    dur = (t1 - t0) / 1e9 if t0 is not None and t1 is not None else 0.0
    about = ", ".join(f"{k} {meta[k]}" for k in ("profile", "rig", "detector", "inpaint", "occluder", "source")
                      if k in meta) or "no run metadata"
    lines = [f"{path}: {info.what}",
             f"  {about}",
             f"  duration {dur:.1f} s, {sum(counts.values())} messages, {frames} camera frames{size}",
             "  streams:"]
    width = max((len(t) for t in counts), default=0)
    lines += [f"    {t:<{width}}  {n}" for t, n in sorted(counts.items())]
    return lines


def _image_note(reader, conn) -> tuple[str, bool]:
    """(encoding and size of an image topic's first message, whether keyservo can use it)."""
    store, why = store_for(conn)
    if store is None:
        return why, False
    try:
        for _, _, raw in reader.messages(connections=[conn]):
            ros = store.deserialize_cdr(raw, conn.msgtype)
            if conn.msgtype == msgs.IMAGE:
                note = f"{ros.encoding} {ros.width}x{ros.height}"
                from_ros.bgr_from_image(ros)
            else:
                img = from_ros.bgr_from_compressed(ros)
                note = f"{ros.format or 'compressed'} {img.shape[1]}x{img.shape[0]}"
            return note, True
    except from_ros.Unsupported as exc:
        return f"not usable: {exc}".split(";")[0], False
    except Exception as exc:  # noqa: BLE001 - say it, do not crash
        return f"first message unreadable ({type(exc).__name__})", False
    return "no messages", False


def _rank(topic: str, msgtype: str) -> tuple[int, int, str]:
    """Which image topic a --map should pick first: raw before compressed, colour-looking names first."""
    name = topic.lower()
    colour = any(w in name for w in ("color", "colour", "rgb", "image_raw"))
    return (0 if msgtype == msgs.IMAGE else 1, 0 if colour else 1, topic)


def describe_bag(info: FileInfo) -> list[str]:
    """Lines about a ROS 2 bag."""
    from rosbags.rosbag2 import Reader

    src = str(info.path)
    if not info.finished:
        raise NotOursError(f"{src}: {info.what}; {RECOVER}")
    try:
        reader = Reader(info.path)
        reader.open()
    except Exception as exc:  # noqa: BLE001
        raise NotOursError(f"{src}: {info.what}, which rosbags cannot open ({' '.join(str(exc).split())})") from None
    try:
        topics = reader.topics
        dur = reader.duration / 1e9 if reader.message_count else 0.0
        lines = [f"{src}: {info.what}",
                 f"  duration {dur:.1f} s, {reader.message_count} messages"
                 + (", written by `keyservo export ros2`: it imports and replays without --map" if info.export else ""),
                 "  topics:"]
        usable_images: list[tuple[str, str]] = []
        joints: list[str] = []
        width = max((len(t) for t in topics), default=0)
        for topic, ti in sorted(topics.items()):
            msgtype = ti.msgtype or "several types"
            note = ""
            if ti.msgtype in IMAGE_TYPES and ti.connections:
                text, ok = _image_note(reader, ti.connections[0])
                note = f"  ({text})"
                if ok:
                    usable_images.append((topic, ti.msgtype))
            elif ti.msgtype == msgs.JOINT_STATE:
                joints.append(topic)
            lines.append(f"    {topic:<{width}}  {msgtype}  {ti.msgcount}{note}")
    finally:
        reader.close()
    maps = []
    if usable_images:
        maps.append(f"--map {sorted(usable_images, key=lambda t: _rank(*t))[0][0]}={keys.CAMERA_IMAGE}")
    if joints:
        maps.append(f"--map {joints[0]}={keys.ROBOT_STATE}")
    if info.export:
        lines.append(f"  import: keyservo import rosbag {src} OUT.mcap")
    elif maps:
        lines.append(f"  a --map that fits: keyservo import rosbag {src} OUT.mcap {' '.join(maps)}")
        lines.append(f"                     keyservo replay {src} {' '.join(maps)} --connect tcp/127.0.0.1:7447")
    else:
        lines.append("  no topic here feeds a rig: keyservo reads sensor_msgs Image, CompressedImage and JointState")
    return lines


def describe_other_mcap(info: FileInfo) -> list[str]:
    lines = [f"{info.path}: {info.what}; keyservo commands read keyservo recordings and ROS 2 bags", "  channels:"]
    with open(info.path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
            chans = summary.channels.values() if summary is not None else ()
        except Exception:  # noqa: BLE001
            chans = ()
        lines += [f"    {c.topic}  {c.message_encoding or 'no encoding'}" for c in sorted(chans, key=lambda c: c.topic)]
    return lines


def inspect(path: str | Path) -> list[str]:
    """The lines ``keyservo inspect`` prints; :class:`NotOursError` for a file that is none of the above."""
    info = identify(path)
    if info.kind == KEYSERVO:
        require_recording(path, "keyservo inspect")   # an empty recording: one line
        return describe_recording(info)
    if info.kind == ROS2:
        return describe_bag(info)
    if info.kind == OTHER_MCAP:
        return describe_other_mcap(info)
    require_recording(path, "keyservo inspect")
    raise AssertionError("unreachable: require_recording raises for every other kind")


def main(argv: Sequence[str] | None = None) -> int:
    ap = ArgumentParser(prog="keyservo inspect", description=__doc__.splitlines()[0])
    ap.add_argument("file", metavar="FILE", help="a recording, a run directory, or a ROS 2 bag (folder or file)")
    args = ap.parse_args(argv)
    try:
        lines = inspect(args.file)
    except NotOursError as exc:
        print(f"keyservo inspect: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
