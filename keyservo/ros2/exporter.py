"""``keyservo export ros2 RUN.mcap OUT``: a keyservo recording as a ROS 2 bag (a rosbag2 folder, CDR).

For each rig ``R`` of the recording, the topics are the keyservo keys with a leading ``/`` (a rig name that is
not a valid ROS name token has its other characters made ``_``):

* ``camera/image``, ``inpaint/image``, ``goal/image``, ``inpaint/goal``: ``sensor_msgs/msg/Image`` (bgr8);
* ``robot/state``: ``sensor_msgs/msg/JointState``;
* ``servo/command``: ``std_msgs/msg/Float64MultiArray`` (what a ros2_control velocity controller takes);
* ``camera/truth``, ``detect/keypoints``, ``track/keypoints``, ``servo/goal``, ``detect/goal``:
  ``keyservo_msgs/msg/Keypoints``;
* ``servo/status``: ``keyservo_msgs/msg/ServoStatus``.

Each message's bag timestamp is the time the recorder received it, and its header stamp its capture time. A
standard-typed topic ``T`` has a sidecar ``T/stamps`` (``keyservo_msgs/msg/Stamps``) that keeps what its type has
no room for: the frame ``seq``, every stage's stamp and a command's joint names, so ``keyservo import rosbag``
gives back the recording it came from. The bag's ``custom_data`` holds the run's metadata and the topic → key
table. Storage: MCAP (default; zstd-compressed chunks) or sqlite3. Malformed messages are skipped and counted.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from common import keys
from common import messages as msg
from common.mcap_io import read_messages, read_metadata
from common.profiles import ProfileError, get_profile
from common.settings import ArgumentParser
from keyservo.ros2 import msgs
from keyservo.ros2.bag_reader import RUN_KEY, TOPICS_KEY
from keyservo.ros2.identify import EXPORT_MARK, NotOursError, require_recording
from keyservo.ros2.to_ros import Builders

STORAGES = ("mcap", "sqlite3")
COMPRESSIONS = ("zstd", "none")
FRAME_STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.GOAL_IMAGE, keys.INPAINT_GOAL)
KEYPOINT_STREAMS = (keys.CAMERA_TRUTH, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS, keys.SERVO_GOAL, keys.DETECT_GOAL)
STREAM_CLASS: dict[str, type[msg.Message]] = {
    **dict.fromkeys(FRAME_STREAMS, msg.Frame), **dict.fromkeys(KEYPOINT_STREAMS, msg.Keypoints),
    keys.ROBOT_STATE: msg.JointState, keys.SERVO_COMMAND: msg.JointCommand, keys.SERVO_STATUS: msg.ServoStatus}
EXPORT_VERSION = "1"
_NOT_ROS = re.compile(r"[^A-Za-z0-9_]")


class Ros2ExportError(ValueError):
    """Arguments or an input that cannot be exported (one line saying what to change)."""


@dataclass(frozen=True)
class Ros2ExportSettings:
    """``rig``: None = every rig; ``storage``: mcap or sqlite3; ``compression``: zstd (MCAP chunks, or each sqlite3
    message) or none."""

    rig: str | None = None
    storage: str = "mcap"
    compression: str = "zstd"

    def __post_init__(self) -> None:
        if self.storage not in STORAGES:
            raise Ros2ExportError(f"--storage {self.storage!r}: choose {' or '.join(STORAGES)}")
        if self.compression not in COMPRESSIONS:
            raise Ros2ExportError(f"--compression {self.compression!r}: choose {' or '.join(COMPRESSIONS)}")
        if self.rig is not None:
            try:
                keys.check_rig(self.rig)
            except ValueError as exc:
                raise Ros2ExportError(f"--rig: {exc}") from None


@dataclass
class Ros2ExportResult:
    """Messages written per bag topic; malformed inputs per stream; streams with no ROS 2 counterpart, counted."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, int] = field(default_factory=dict)
    not_exported: dict[str, int] = field(default_factory=dict)


def ros_topic(rig: str, stream: str) -> str:
    """``/keyservo/<rig>/<stream>``, the rig made a valid ROS name token."""
    token = _NOT_ROS.sub("_", rig)
    if token[:1].isdigit():
        token = "_" + token
    return f"/{keys.PREFIX}/{token}/{stream}"


def _keypoint_names(meta: dict[str, str]) -> tuple[str, ...]:
    try:
        return get_profile(meta.get("profile", "")).marker_names
    except ProfileError:
        return ()


def _msgdef(name: str) -> tuple[str, str]:
    """The stored definition of a keyservo_msgs type: its commented text, then the types it uses."""
    store = msgs.typestore()
    generated, _ = store.generate_msgdef(name, ros_version=2)
    sep = "=" * 80 + "\n"
    deps = generated.split(sep, 1)[1] if sep in generated else ""
    return msgs.DEFINITIONS[name] + (sep + deps if deps else ""), store.hash_rihs01(name)


class _BagOut:
    """The rosbags writer and the connections made so far."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.conns: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.store = msgs.typestore()

    def write(self, topic: str, msgtype: str, t_ns: int, ros: object) -> None:
        conn = self.conns.get(topic)
        if conn is None:
            if msgtype in msgs.DEFINITIONS:
                text, digest = _msgdef(msgtype)
                conn = self.writer.add_connection(topic, msgtype, msgdef=text, rihs01=digest)
            else:
                conn = self.writer.add_connection(topic, msgtype, typestore=self.store)
            self.conns[topic] = conn
        self.writer.write(conn, t_ns, self.store.serialize_cdr(ros, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1


def export_ros2(src: str | os.PathLike[str], dst: str | os.PathLike[str],
                settings: Ros2ExportSettings | None = None) -> Ros2ExportResult:
    """Write the ROS 2 bag of the recording ``src`` (a .mcap or a run directory) as the folder ``dst``."""
    s = settings or Ros2ExportSettings()
    try:
        src_p = require_recording(src, "keyservo export ros2")
    except NotOursError as exc:
        raise Ros2ExportError(str(exc)) from None
    dst_p = Path(dst)
    if dst_p.exists():
        raise Ros2ExportError(f"OUT {dst_p} exists; a ROS 2 bag is a new folder: remove it or pick another name")
    if not dst_p.parent.is_dir():
        raise Ros2ExportError(f"OUT {dst_p}: folder {dst_p.parent} does not exist; create it or pick another path")
    meta = read_metadata(src_p)
    names = _keypoint_names(meta)
    build = Builders()
    staging = dst_p.parent / f".{dst_p.name}.part"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    result = Ros2ExportResult(dst_p)
    table: dict[str, str] = {}
    try:
        writer = Writer(staging / dst_p.name, version=Writer.VERSION_LATEST,
                        storage_plugin=StoragePlugin.MCAP if s.storage == "mcap" else StoragePlugin.SQLITE3)
        if s.compression == "zstd":
            mode = CompressionMode.STORAGE if s.storage == "mcap" else CompressionMode.MESSAGE
            writer.set_compression(mode, CompressionFormat.ZSTD)
        writer.set_custom_data(EXPORT_MARK, EXPORT_VERSION)
        writer.set_custom_data(RUN_KEY, json.dumps(meta, sort_keys=True))
        writer.open()
        out = _BagOut(writer)
        try:
            for rec in read_messages(src_p, topics=f"{keys.PREFIX}/**"):
                where = keys.split_key(rec.topic)
                if where is None or (s.rig is not None and where[0] != s.rig):
                    continue
                rig, stream = where
                cls = STREAM_CLASS.get(stream)
                if cls is None:
                    result.not_exported[stream] = result.not_exported.get(stream, 0) + 1
                    continue
                try:
                    m = cls.decode(rec.payload)
                except msg.MessageError:
                    result.malformed[stream] = result.malformed.get(stream, 0) + 1
                    continue
                topic = ros_topic(rig, stream)
                table[topic] = rec.topic
                _write_one(out, build, topic, m, rec.log_time_ns, rig, names)
        except BaseException:
            writer.abort()
            raise
        writer.set_custom_data(TOPICS_KEY, json.dumps(table, sort_keys=True))
        writer.close()
        (staging / dst_p.name).rename(dst_p)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    result.counts = dict(sorted(out.counts.items()))
    return result


def _write_one(out: _BagOut, build: Builders, topic: str, m: msg.Message, log_ns: int, rig: str,
               names: tuple[str, ...]) -> None:
    stamp = msg.source_time_ns(m, log_ns)
    frame_id = f"{_NOT_ROS.sub('_', rig)}_camera"
    if isinstance(m, msg.Frame):
        out.write(topic, msgs.IMAGE, log_ns, build.image(m, stamp, frame_id))
    elif isinstance(m, msg.JointState):
        out.write(topic, msgs.JOINT_STATE, log_ns, build.joint_state(m, stamp))
    elif isinstance(m, msg.JointCommand):
        out.write(topic, msgs.FLOAT64_ARRAY, log_ns, build.command(m))
    elif isinstance(m, msg.Keypoints):
        kp_names = names if len(names) == len(m.xy) else tuple(f"kp{i}" for i in range(len(m.xy)))
        out.write(topic, msgs.KEYPOINTS, log_ns, build.keypoints(m, stamp, frame_id, kp_names))
        return
    elif isinstance(m, msg.ServoStatus):
        out.write(topic, msgs.SERVO_STATUS, log_ns, build.status(m, stamp))
        return
    joint_names = m.names if isinstance(m, msg.JointCommand) else ()
    out.write(topic + msgs.STAMPS_SUFFIX, msgs.STAMPS, log_ns, build.stamps(m, stamp, joint_names))


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: ``argv`` is what follows ``keyservo export ros2``."""
    ap = ArgumentParser(prog="keyservo export ros2", description="Write a recording as a ROS 2 bag (rosbag2 "
                        "folder, CDR): images, joint states, velocity commands, keypoints, servo status.")
    ap.add_argument("run", metavar="RUN.mcap", help="a keyservo recording (or a run directory)")
    ap.add_argument("out", metavar="OUT", help="the bag folder to write (must not exist)")
    ap.add_argument("--rig", default=None, help="export only this rig (default: every rig)")
    ap.add_argument("--storage", default="mcap", help="mcap (default) or sqlite3")
    ap.add_argument("--compression", default="zstd", help="zstd (default) or none")
    args = ap.parse_args(argv)
    try:
        res = export_ros2(args.run, args.out, Ros2ExportSettings(rig=args.rig, storage=args.storage,
                                                                 compression=args.compression))
    except Ros2ExportError as exc:
        print(f"keyservo export ros2: {exc}", file=sys.stderr)
        return 2
    print(f"{res.path}: " + ", ".join(f"{t} {n}" for t, n in res.counts.items()))
    if res.malformed:
        print(f"skipped malformed: {res.malformed}", file=sys.stderr)
    if res.not_exported:
        print(f"not exported (no ROS 2 counterpart): {res.not_exported}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
