"""``--map TOPIC=KEY``: which bag topic becomes which keyservo stream, and which ROS 2 types each stream takes.

``KEY`` is a stream (``camera/image``; the rig comes from ``--rig``) or a full key (``keyservo/sim0/camera/image``).
A stream takes these types:

* ``camera/image``, ``inpaint/image``, ``goal/image`` (and ``inpaint/goal``): ``sensor_msgs/msg/Image``
  (bgr8, rgb8, mono8, bgra8, rgba8) or ``sensor_msgs/msg/CompressedImage`` (jpeg, png);
* ``robot/state``: ``sensor_msgs/msg/JointState``;
* ``servo/command``: ``std_msgs/msg/Float64MultiArray`` (a velocity controller's command);
* ``camera/truth``, ``detect/keypoints``, ``track/keypoints``, ``servo/goal`` (and ``detect/goal``):
  ``keyservo_msgs/msg/Keypoints``;
* ``servo/status``: ``keyservo_msgs/msg/ServoStatus``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from common import keys
from keyservo.ros2 import msgs

IMAGE_TYPES = (msgs.IMAGE, msgs.COMPRESSED_IMAGE)
STREAM_TYPES: Mapping[str, tuple[str, ...]] = MappingProxyType({
    keys.CAMERA_IMAGE: IMAGE_TYPES,
    keys.INPAINT_IMAGE: IMAGE_TYPES,
    keys.GOAL_IMAGE: IMAGE_TYPES,
    keys.INPAINT_GOAL: IMAGE_TYPES,
    keys.ROBOT_STATE: (msgs.JOINT_STATE,),
    keys.SERVO_COMMAND: (msgs.FLOAT64_ARRAY,),
    keys.CAMERA_TRUTH: (msgs.KEYPOINTS,),
    keys.DETECT_KEYPOINTS: (msgs.KEYPOINTS,),
    keys.TRACK_KEYPOINTS: (msgs.KEYPOINTS,),
    keys.SERVO_GOAL: (msgs.KEYPOINTS,),
    keys.DETECT_GOAL: (msgs.KEYPOINTS,),
    keys.SERVO_STATUS: (msgs.SERVO_STATUS,),
})
_ROS_NAME = re.compile(r"^/?[A-Za-z_~{][A-Za-z0-9_/{}~]*$")


class MapError(ValueError):
    """A ``--map`` that cannot be used (one line saying what to change)."""


@dataclass(frozen=True)
class TopicMap:
    """One ``--map``: the bag topic and the keyservo stream it becomes (on the rig given by ``rig``)."""

    topic: str
    stream: str
    rig: str | None = None          # a full key names its rig; None: the command's --rig

    def key(self, rig: str) -> str:
        return keys.key(self.rig or rig, self.stream)

    def __str__(self) -> str:
        return f"{self.topic}={self.stream if self.rig is None else keys.key(self.rig, self.stream)}"


def parse_map(text: str) -> TopicMap:
    """``/camera/color/image_raw=camera/image`` (or ``=keyservo/sim0/camera/image``) → a :class:`TopicMap`."""
    topic, sep, key = text.partition("=")
    topic, key = topic.strip(), key.strip().strip("/")
    if not sep or not topic or not key:
        raise MapError(f"--map {text!r}: write TOPIC=KEY, e.g. --map /camera/color/image_raw=camera/image")
    if not _ROS_NAME.match(topic):
        raise MapError(f"--map {text!r}: {topic!r} is not a ROS 2 topic name")
    rig = None
    if key.startswith(keys.PREFIX + "/"):
        parts = key.split("/", 2)
        if len(parts) != 3:
            raise MapError(f"--map {text!r}: a full key is keyservo/RIG/STREAM, e.g. keyservo/sim0/camera/image")
        rig, key = parts[1], parts[2]
        try:
            keys.check_rig(rig)
        except ValueError as exc:
            raise MapError(f"--map {text!r}: {exc}") from None
    if key not in STREAM_TYPES:
        raise MapError(f"--map {text!r}: {key!r} is not a stream a bag can feed; choose one of "
                       f"{', '.join(STREAM_TYPES)}")
    return TopicMap(topic if topic.startswith("/") else "/" + topic, key, rig)


def check_maps(maps: Iterable[TopicMap], rig: str) -> tuple[TopicMap, ...]:
    """The maps, each topic and each key at most once."""
    maps = tuple(maps)
    seen_topic: dict[str, TopicMap] = {}
    seen_key: dict[str, TopicMap] = {}
    for m in maps:
        if m.topic in seen_topic:
            raise MapError(f"--map {m} and --map {seen_topic[m.topic]}: map each topic once")
        k = m.key(rig)
        if k in seen_key:
            raise MapError(f"--map {m} and --map {seen_key[k]}: two topics feed {k}; keep one")
        seen_topic[m.topic], seen_key[k] = m, m
    return maps


def check_type(m: TopicMap, msgtype: str) -> None:
    """Refuse a topic whose type the stream does not take."""
    want = STREAM_TYPES[m.stream]
    if msgtype not in want:
        raise MapError(f"--map {m}: {m.topic} is {msgtype}, but {m.stream} takes {' or '.join(want)}; "
                       f"map it to {' or '.join(s for s, t in STREAM_TYPES.items() if msgtype in t) or 'nothing'}")


def streams_for(msgtype: str) -> tuple[str, ...]:
    """The streams a topic of ``msgtype`` can feed (empty when none)."""
    return tuple(s for s, types in STREAM_TYPES.items() if msgtype in types)
