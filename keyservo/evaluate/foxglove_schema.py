"""keyservo messages in the schemas the Foxglove app displays, shared by the exporter and the live bridge.

:class:`Converter` turns one decoded keyservo message into the Foxglove messages of its topic (topics keep the
keyservo key, with a leading ``/``): a ``foxglove.CompressedImage`` per camera or inpainted frame (and, on each
camera frame, the ``foxglove.ImageAnnotations`` of the goal in force), an ``ImageAnnotations`` per keypoint
message, stamped with its image's capture time, and JSON (with a JSON schema) for joint state, command and
servo status. :class:`Channels` creates the matching foxglove channels in one context and counts what it logs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import cv2
import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from common import keys
from common import messages as msg
from common.messages import source_time_ns
from keyservo.evaluate.score import reported
from keyservo.evaluate.video import DETECT_BGR, GOAL_BGR, TRACK_BGR, TRUTH_BGR

KP_STYLE = MappingProxyType({keys.DETECT_KEYPOINTS: (DETECT_BGR, 10.0), keys.TRACK_KEYPOINTS: (TRACK_BGR, 6.0),
                             keys.CAMERA_TRUTH: (TRUTH_BGR, 4.0), keys.SERVO_GOAL: (GOAL_BGR, 12.0)})
IMAGE_STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE)
JSON_STREAMS = (keys.ROBOT_STATE, keys.SERVO_COMMAND, keys.SERVO_STATUS)
STREAMS = (*IMAGE_STREAMS, *KP_STYLE, *JSON_STREAMS)
IMAGE, ANNOTATIONS, JSON, LOG = "image", "annotations", "json", "log"   # the kinds of channel
MAX_CAPTURES = 4096   # seq -> capture time remembered per rig, for keypoint messages without a capture stamp


def kind_of(stream: str) -> str:
    """The kind of channel a keyservo stream is exported on."""
    return IMAGE if stream in IMAGE_STREAMS else ANNOTATIONS if stream in KP_STYLE else JSON


def topic_of(rig: str, stream: str) -> str:
    return f"/{keys.key(rig, stream)}"


def timestamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(bgr: tuple[int, int, int], alpha: float = 1.0) -> fm.Color:
    return fm.Color(r=bgr[2] / 255, g=bgr[1] / 255, b=bgr[0] / 255, a=alpha)


def shown_keypoints(stream: str, kp: msg.Keypoints) -> np.ndarray:
    """Indices of the keypoints exported for a message: track's reported ones, else the visible ones."""
    mask = reported(kp) if stream == keys.TRACK_KEYPOINTS else np.asarray(kp.visible, bool)
    return np.flatnonzero(mask & np.isfinite(kp.xy).all(axis=1))


def annotations(stream: str, kp: msg.Keypoints, t_ns: int) -> fm.ImageAnnotations:
    """The keypoints as one points annotation (one colour per point) and a text label per point."""
    bgr, size = KP_STYLE[stream]
    idx = shown_keypoints(stream, kp)
    ts = timestamp(t_ns)
    predicted = kp.status != msg.KP_MEASURED
    colors = [_color(bgr, 0.5 if stream == keys.TRACK_KEYPOINTS and predicted[k] else 1.0) for k in idx]
    points = fm.PointsAnnotation(timestamp=ts, type=fm.PointsAnnotationType.Points, thickness=size,
                                 points=[fm.Point2(x=float(kp.xy[k, 0]), y=float(kp.xy[k, 1])) for k in idx],
                                 outline_colors=colors, outline_color=_color(bgr), fill_color=_color(bgr))
    texts = [fm.TextAnnotation(timestamp=ts, position=fm.Point2(x=float(kp.xy[k, 0]) + 6, y=float(kp.xy[k, 1]) - 6),
                               text=f"{kp.kind} {k}", font_size=10.0, text_color=_color(bgr),
                               background_color=fm.Color(r=0, g=0, b=0, a=0.5)) for k in idx] \
        if stream == keys.TRACK_KEYPOINTS else []
    return fm.ImageAnnotations(points=[points], texts=texts)


def _floats(a: np.ndarray | None) -> Any:
    return None if a is None else a.tolist()   # decoded arrays are finite


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def as_json(m: msg.Message) -> dict[str, Any]:
    """The exported JSON of a JointState, JointCommand or ServoStatus (non-finite numbers as null)."""
    head: dict[str, Any] = {"seq": m.seq, "stamps": dict(m.stamps)}
    if isinstance(m, msg.JointState):
        return {**head, "names": list(m.names), "q": m.q.tolist(), "qdot": m.qdot.tolist()}
    if isinstance(m, msg.JointCommand):
        return {**head, "names": list(m.names), "qdot": m.qdot.tolist()}
    if isinstance(m, msg.ServoStatus):
        return {**head, "phase": m.phase, "error_px": m.error_px, "cond": _finite(m.cond), "reason": m.reason,
                "dq": _floats(m.dq), "feature_error": _floats(m.feature_error), "jhat": _floats(m.jhat)}
    raise TypeError(f"no JSON export for {type(m).__name__}")


_NUMS = {"type": "array", "items": {"type": "number"}}
_HEAD = {"seq": {"type": "integer"}, "stamps": {"type": "object", "additionalProperties": {"type": "integer"},
                                                 "description": "stage -> wall-clock ns"}}
_JSON_TYPES = MappingProxyType({keys.ROBOT_STATE: msg.JointState, keys.SERVO_COMMAND: msg.JointCommand,
                                keys.SERVO_STATUS: msg.ServoStatus})


def json_schema(stream: str) -> dict[str, Any]:
    """The JSON schema of an exported JSON stream (robot/state, servo/command, servo/status)."""
    body: dict[str, Any] = {
        keys.ROBOT_STATE: {"names": {"type": "array", "items": {"type": "string"}},
                           "q": {**_NUMS, "description": "rad"}, "qdot": {**_NUMS, "description": "rad/s"}},
        keys.SERVO_COMMAND: {"names": {"type": "array", "items": {"type": "string"}},
                             "qdot": {**_NUMS, "description": "rad/s"}},
        keys.SERVO_STATUS: {"phase": {"type": "string", "enum": list(msg.SERVO_PHASES)},
                            "error_px": {"type": "number", "description": "||e|| px"},
                            "cond": {"type": ["number", "null"], "description": "condition number of J-hat"},
                            "reason": {"type": "string"},
                            "dq": {"type": ["array", "null"], "items": {"type": "number"}},
                            "feature_error": {"type": ["array", "null"], "items": {"type": "number"},
                                              "description": "e = p - p* px"},
                            "jhat": {"type": ["array", "null"], "items": _NUMS}},
    }[stream]
    title = {keys.ROBOT_STATE: "keyservo.JointState", keys.SERVO_COMMAND: "keyservo.JointCommand",
             keys.SERVO_STATUS: "keyservo.ServoStatus"}[stream]
    return {"title": title, "type": "object", "properties": {**_HEAD, **body}, "required": ["seq", "stamps"]}


def decode(stream: str, payload: bytes) -> msg.Message:
    """The message of ``payload``, checked against what ``stream`` carries; one MessageError otherwise."""
    m = msg.decode_any(payload)
    want = msg.Frame if stream in IMAGE_STREAMS else msg.Keypoints if stream in KP_STYLE else _JSON_TYPES[stream]
    if not isinstance(m, want):
        raise msg.MessageError(f"{type(m).__name__} on {stream}")
    return m


@dataclass(frozen=True)
class Item:
    """One Foxglove message to log: its topic, the kind of channel, the keyservo stream, the message, its time."""

    topic: str
    kind: str
    stream: str
    message: Any
    t_ns: int


class Converter:
    """keyservo messages to Foxglove ones; it remembers, per rig, the goal in force and its frames' capture times.

    ``wanted(topic)``: whether anyone takes that topic; an image nobody takes is not encoded (the live bridge).
    """

    def __init__(self, image_format: str = "jpeg", jpeg_quality: int = 90,
                 wanted: Callable[[str], bool] | None = None) -> None:
        self.format = image_format
        self._ext = ".jpg" if image_format == "jpeg" else ".png"
        self._params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if image_format == "jpeg" else []
        self._wanted = wanted or (lambda topic: True)
        self._captures: dict[str, dict[int, int]] = {}   # rig -> seq -> capture ns of its camera frames
        self._goals: dict[str, msg.Keypoints] = {}        # rig -> the goal in force

    def compressed(self, frame: msg.Frame, t_ns: int) -> fm.CompressedImage:
        ok, buf = cv2.imencode(self._ext, frame.image, self._params)
        if not ok:
            raise msg.MessageError(f"cannot encode a {frame.image.shape} image as {self.format}")
        return fm.CompressedImage(timestamp=timestamp(t_ns), frame_id="camera", data=buf.tobytes(),
                                  format=self.format)

    def convert(self, rig: str, stream: str, m: msg.Message, log_ns: int) -> list[Item]:
        """The Foxglove messages of ``m`` (from :func:`decode`), received on ``rig``'s ``stream`` at ``log_ns``."""
        topic = topic_of(rig, stream)
        if isinstance(m, msg.Frame):
            t = source_time_ns(m, log_ns)
            out = []
            if stream == keys.CAMERA_IMAGE:
                caps = self._captures.setdefault(rig, {})
                caps[m.seq] = t
                while len(caps) > MAX_CAPTURES:
                    del caps[next(iter(caps))]
            if self._wanted(topic):
                out.append(Item(topic, IMAGE, stream, self.compressed(m, t), t))
            goal_topic = topic_of(rig, keys.SERVO_GOAL)
            if stream == keys.CAMERA_IMAGE and rig in self._goals and self._wanted(goal_topic):
                out.append(Item(goal_topic, ANNOTATIONS, keys.SERVO_GOAL,
                                annotations(keys.SERVO_GOAL, self._goals[rig], t), t))
            return out
        if isinstance(m, msg.Keypoints):
            if stream == keys.SERVO_GOAL:
                self._goals[rig] = m
                return []
            t = int(m.stamps["capture"]) if "capture" in m.stamps else \
                self._captures.get(rig, {}).get(m.seq, source_time_ns(m, log_ns))
            return [Item(topic, ANNOTATIONS, stream, annotations(stream, m, t), t)]
        t = source_time_ns(m, log_ns)
        return [Item(topic, JSON, stream, as_json(m), t)]


class Channels:
    """The foxglove channels of one context (created on first use, or ahead with :meth:`open`) and their counts."""

    def __init__(self, ctx: foxglove.Context) -> None:
        self.ctx = ctx
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def open(self, topic: str, kind: str, stream: str = "") -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            ctx = self.ctx
            ch = self.channels[topic] = \
                fch.CompressedImageChannel(topic, context=ctx) if kind == IMAGE else \
                fch.ImageAnnotationsChannel(topic, context=ctx) if kind == ANNOTATIONS else \
                fch.LogChannel(topic, context=ctx) if kind == LOG else \
                foxglove.Channel(topic, schema=json_schema(stream), context=ctx)
        return ch

    def has_sinks(self, topic: str) -> bool:
        ch = self.channels.get(topic)
        return ch is not None and ch.has_sinks()

    def log(self, item: Item) -> None:
        self.open(item.topic, item.kind, item.stream).log(item.message, log_time=int(item.t_ns))
        self.counts[item.topic] = self.counts.get(item.topic, 0) + 1
